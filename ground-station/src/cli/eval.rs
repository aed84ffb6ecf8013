//! `ground-station eval`: the ground and obstacle detection scored against the
//! simulator's per-pixel truth, for each ground method on the same frames
//! (see `ground_station::eval`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use ground_station::eval::{eval_worlds, EvalOptions, Scores};
use ground_station::pipeline::GroundMethod;
use rover_sim::world::{World, BUNDLED};

/// Arguments of `ground-station eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Worlds: bundled names or TOML files (default: every bundled world).
    pub worlds: Vec<String>,
    /// Print one JSON object (per world and method) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Camera mode: 848x480 or 424x240.
    #[arg(long, default_value = "848x480", value_parser = parse_resolution)]
    pub resolution: (u32, u32),
    /// Frames per world at most (15 fps).
    #[arg(long, default_value_t = 150)]
    pub frames: usize,
    /// Methods to score, comma-separated: zones (ours), plane (single-plane RANSAC, the paper's baseline).
    #[arg(long, value_delimiter = ',', default_value = "zones,plane")]
    pub methods: Vec<MethodArg>,
    /// Write the scored frames with their truth as labelled PCDs into this directory
    /// (DIR/<world>/<frame>.pcd and DIR/index.json), e.g. for scripts/patchwork-eval.sh;
    /// about 4 MB a frame at 848x480, so mind --frames.
    #[arg(long)]
    pub export: Option<PathBuf>,
}

/// Value of `--methods`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum MethodArg {
    Zones,
    Plane,
}

fn parse_resolution(s: &str) -> Result<(u32, u32), String> {
    match s {
        "848x480" => Ok((848, 480)),
        "424x240" => Ok((424, 240)),
        _ => Err(format!("{s:?} is not 848x480 or 424x240")),
    }
}

fn load(name: &str) -> anyhow::Result<World> {
    if name.ends_with(".toml") || std::path::Path::new(name).exists() {
        Ok(World::load(std::path::Path::new(name))?)
    } else {
        Ok(World::bundled(name)?)
    }
}

/// Runs `ground-station eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let names: Vec<String> = if args.worlds.is_empty() { BUNDLED.iter().map(|(n, _)| n.to_string()).collect() } else { args.worlds.clone() };
    let worlds = names.iter().map(|n| load(n)).collect::<anyhow::Result<Vec<_>>>()?;
    if args.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let mut methods: Vec<GroundMethod> = Vec::new();
    for m in &args.methods {
        let m = match m {
            MethodArg::Zones => GroundMethod::Zones,
            MethodArg::Plane => GroundMethod::Plane,
        };
        if !methods.contains(&m) {
            methods.push(m);
        }
    }
    let opts = EvalOptions {
        width: args.resolution.0,
        height: args.resolution.1,
        max_frames: args.frames,
        methods,
        export: args.export.clone(),
        ..EvalOptions::default()
    };
    // The bar goes to stderr and only to a terminal; results go to stdout.
    let bar = ProgressBar::with_draw_target(Some((worlds.len() * args.frames) as u64), ProgressDrawTarget::stderr());
    bar.set_style(ProgressStyle::with_template("{prefix:>14} [{bar:30}] {pos}/{len} frames, {elapsed} ({eta} left)").expect("valid template").progress_chars("=> "));
    let mut current = String::new();
    let mut done_in_world = 0u64;
    let mut finished = 0u64;
    let results = eval_worlds(&worlds, &opts, &mut |w| {
        if w != current {
            if !current.is_empty() {
                finished += 1;
            }
            current = w.to_string();
            done_in_world = 0;
            bar.set_prefix(current.clone());
            bar.set_position(finished * args.frames as u64);
        }
        done_in_world += 1;
        bar.set_position(finished * args.frames as u64 + done_in_world);
    })
    .context("evaluating")?;
    bar.finish_and_clear();
    if args.json {
        let worlds: serde_json::Map<String, serde_json::Value> =
            results.iter().map(|(w, s)| (w.clone(), serde_json::Value::Array(s.iter().map(Scores::to_json).collect()))).collect();
        let v = serde_json::json!({"resolution": format!("{}x{}", opts.width, opts.height), "worlds": worlds});
        println!("{v}");
        return Ok(());
    }
    println!(
        "{:<15} {:<6} {:>6}  {:>17}  {:>17}  {:>9} {:>6}  {:>7}  {:<26} {:>6}",
        "world", "method", "frames", "ground P/R/F1 %", "obstacle P/R/F1 %", "obj rec", "prec", "false", "hazards: seen at / stop m", "ms"
    );
    let pct = |v: f64| format!("{:.1}", 100.0 * v);
    for (w, scores) in &results {
        for s in scores {
            let hz: Vec<String> = s
                .hazards
                .iter()
                .map(|h| match h.first_detected_m {
                    Some(d) => format!("{d:.2}/{:.2}{}", h.stopping_distance_m, if h.in_time { "" } else { " LATE" }),
                    None => "never".into(),
                })
                .collect();
            println!(
                "{:<15} {:<6} {:>6}  {:>17}  {:>17}  {:>9} {:>6}  {:>6}%  {:<26} {:>6.2}",
                w,
                s.method,
                s.frames,
                format!("{}/{}/{}", pct(s.ground.precision()), pct(s.ground.recall()), pct(s.ground.f1())),
                format!("{}/{}/{}", pct(s.obstacle.precision()), pct(s.obstacle.recall()), pct(s.obstacle.f1())),
                format!("{}/{}", s.obstacles_found, s.obstacles_visible),
                pct(s.obstacle_precision()),
                pct(s.false_obstacle_rate()),
                if hz.is_empty() { "-".into() } else { hz.join(" ") },
                s.ms_per_frame
            );
        }
    }
    println!();
    println!(
        "{:<20} {:<6} {:>21}  {:>17}  {:>15}  {:>6} {:>12}  {:>6}",
        "tracking", "method", "velocity err mean/p95", "labels right %", "moving right", "id sw", "false /min", "ms"
    );
    for (w, scores) in &results {
        for s in scores {
            let t = &s.tracking;
            println!(
                "{:<20} {:<6} {:>21}  {:>17}  {:>15}  {:>6} {:>12}  {:>6.3}",
                w,
                s.method,
                if t.velocity_samples == 0 { "-".into() } else { format!("{:.3}/{:.3} m/s", t.velocity_error_mean_mps, t.velocity_error_p95_mps) },
                format!("{} ({}/{})", pct(t.label_accuracy()), t.labels_correct, t.labels_scored),
                format!("{}/{}", t.moving_labels_correct, t.moving_labels_scored),
                t.id_switches,
                format!("{} ({:.1})", t.false_tracks, t.false_tracks_per_min),
                t.ms_per_frame
            );
        }
    }
    Ok(())
}
