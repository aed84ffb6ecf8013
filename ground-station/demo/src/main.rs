//! `rover-demo`: a simulated rover driving a course through the real station
//! over real QUIC on loopback, shown live in the terminal (or, with
//! `--headless --json`, one JSON summary). `--duration` is sim time.

mod live_view;
mod render_bench;

use std::io::IsTerminal;
use std::path::Path;

use anyhow::Context;
use clap::Parser;
use rover_demo::{run_demo, DemoOptions, DemoReport, Snapshot};
use rover_sim::render::NoiseParams;
use rover_sim::world::{World, BUNDLED};

use live_view::LiveView;

fn main() -> std::process::ExitCode {
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Arguments of `rover-demo`.
#[derive(Parser, Debug)]
#[command(name = "rover-demo", version, about = "A simulated rover driving a course through the real station over QUIC on loopback")]
struct Args {
    /// World: a bundled name (see --list-worlds) or a TOML file.
    #[arg(long, default_value = "indoor_three")]
    pub world: String,
    /// No live view; print a summary at the end.
    #[arg(long)]
    pub headless: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Give up after this many seconds of sim time.
    #[arg(long, default_value_t = 120.0)]
    pub duration: f64,
    /// Camera mode: 848x480 or 424x240.
    #[arg(long, default_value = "848x480")]
    pub resolution: String,
    #[arg(long, default_value_t = 15.0)]
    pub fps: f32,
    /// Run as fast as the loop allows (the default with --headless) instead of in real time.
    #[arg(long)]
    pub fast: bool,
    /// Free-running sim instead of lock-step: link timing then changes the outcome.
    #[arg(long)]
    pub free_running: bool,
    /// Override the world's noise seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// List the bundled worlds and exit.
    #[arg(long)]
    pub list_worlds: bool,
    /// Perfect depth: no D435 noise, holes or edge artefacts.
    #[arg(long)]
    pub no_noise: bool,
    /// Lock-step: ms the camera waits for the command on its frame before re-sending the instant.
    #[arg(long, default_value_t = 400)]
    pub lockstep_wait_ms: u64,
    /// Print the station's decision for every frame to stderr.
    #[arg(long)]
    pub trace: bool,
    /// Time the virtual camera: render N frames of the world at each D435 mode and print ms/frame.
    #[arg(long, value_name = "N")]
    pub bench_render: Option<u32>,
    /// Serve the station's web dashboard here (open the URL it prints on stderr;
    /// port 0 picks a free one). Off with --headless unless given.
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<std::net::SocketAddr>,
    /// No dashboard.
    #[arg(long, conflicts_with = "dashboard")]
    pub no_dashboard: bool,
    /// Serve the station's view to Foxglove (or ROS tooling) here, loopback only
    /// (e.g. 127.0.0.1:8765; open it in Foxglove as a "Foxglove WebSocket" connection).
    #[arg(long, value_name = "ADDR")]
    pub foxglove: Option<std::net::SocketAddr>,
    /// Also write every command the rover applies to this file (the log drive's JSON lines).
    #[arg(long, value_name = "FILE")]
    pub drive_log: Option<std::path::PathBuf>,
}

/// Where the live (not headless) demo serves its dashboard by default.
const DEFAULT_DASHBOARD: &str = "127.0.0.1:8433";

fn run(args: Args) -> anyhow::Result<()> {
    if args.list_worlds {
        for (name, _) in BUNDLED {
            let w = World::bundled(name)?;
            println!("{name:14} {}{}", w.description, if w.reachable { "" } else { " (goal unreachable)" });
        }
        return Ok(());
    }
    let mut world = resolve_world(&args.world)?;
    if let Some(s) = args.seed {
        world.seed = s;
    }
    let (width, height) = parse_resolution(&args.resolution)?;
    if let Some(n) = args.bench_render {
        return render_bench::bench_render(&world, n.max(1), args.fps, !args.no_noise);
    }
    let opts = DemoOptions {
        world,
        width,
        height,
        fps: args.fps,
        duration_s: args.duration,
        realtime: !(args.headless || args.fast),
        lockstep: !args.free_running,
        trace: args.trace,
        lockstep_wait_ms: args.lockstep_wait_ms,
        noise: NoiseParams { enabled: !args.no_noise, ..NoiseParams::default() },
        dashboard: match (args.dashboard, args.no_dashboard || args.headless) {
            (Some(a), _) => Some(a),
            (None, true) => None,
            // The default port may be taken (another station, a second demo): then any free one.
            (None, false) => {
                let default: std::net::SocketAddr = DEFAULT_DASHBOARD.parse().expect("a valid address");
                Some(if std::net::TcpListener::bind(default).is_ok() { default } else { std::net::SocketAddr::from(([127, 0, 0, 1], 0)) })
            }
        },
        drive_log: args.drive_log.clone(),
        foxglove: args.foxglove,
        ..DemoOptions::new(World::bundled("indoor_three")?)
    };
    let report = if args.headless {
        run_demo(&opts, None).context("demo")?
    } else {
        let tty = std::io::stdout().is_terminal();
        let mut view = LiveView::new(tty);
        let r = run_demo(&opts, Some(&mut |s: &Snapshot| view.draw(s)));
        view.finish();
        r.context("demo")?
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

/// A bundled world by name, else a TOML file.
fn resolve_world(spec: &str) -> anyhow::Result<World> {
    if BUNDLED.iter().any(|(n, _)| *n == spec) {
        return Ok(World::bundled(spec)?);
    }
    let path = Path::new(spec);
    if path.exists() {
        return Ok(World::load(path)?);
    }
    let names: Vec<_> = BUNDLED.iter().map(|(n, _)| *n).collect();
    anyhow::bail!("--world {spec:?}: neither a bundled world ({}) nor an existing file", names.join(", "))
}

fn parse_resolution(s: &str) -> anyhow::Result<(u32, u32)> {
    match s {
        "848x480" => Ok((848, 480)),
        "424x240" => Ok((424, 240)),
        _ => anyhow::bail!("--resolution {s:?}: the D435 modes simulated are 848x480 and 424x240"),
    }
}

fn print_report(r: &DemoReport) {
    println!("world {}: {} after {:.1} s sim ({:.1} s wall)", r.world, r.end, r.sim_time_s, r.wall_s);
    println!(
        "  reached goal: {}{}  collisions: {}  fell: {}  min clearance: {:.3} m  distance: {:.2} m",
        r.reached_goal,
        r.time_to_goal_s.map(|t| format!(" in {t:.1} s")).unwrap_or_default(),
        r.collisions,
        r.fell,
        r.min_clearance_m,
        r.distance_m
    );
    println!(
        "  frames: {}  fps: {:.1}  latency p50 {:.1} ms  p99 {:.1} ms  lock-step holds: {}",
        r.frames, r.fps, r.latency_ms.p50, r.latency_ms.p99, r.lockstep_holds
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worlds_resolve_by_name_or_file_and_errors_name_the_input() {
        assert_eq!(resolve_world("narrow_gap").unwrap().name, "narrow_gap");
        let e = resolve_world("no_such_world").unwrap_err().to_string();
        assert!(e.contains("no_such_world") && e.contains("indoor_three"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.toml");
        std::fs::write(&p, "name='mine'\n[start]\nx=0\ny=0\n[goal]\nx=2\ny=0\n").unwrap();
        assert_eq!(resolve_world(p.to_str().unwrap()).unwrap().name, "mine");
        assert!(parse_resolution("640x480").is_err());
    }
}
