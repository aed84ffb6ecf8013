//! `rover-agent calibrate-mount`: the camera's height, pitch and roll fitted
//! from a few seconds of frames of flat floor (live camera, a librealsense
//! recording or one of ours), printed with their one-sigma uncertainty, and
//! written into a rover.toml's `[camera.mount]` on request (`--write`; the
//! rest of the file, comments included, is kept).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use rover_agent::mount_fit::{combine, fit_floor_in_depth, MountEstimate};
use rover_agent::source::Pacing;

/// Arguments of `rover-agent calibrate-mount`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where frames come from (as `record --source`): `realsense[:FILE.bag|.db3]`,
    /// `replay:FILE`, `pcd:PATH`. Point the camera at flat, open floor.
    #[arg(long)]
    pub source: String,
    /// Frames to fit (about 3 s at 30 fps).
    #[arg(long, default_value_t = 90)]
    pub frames: u64,
    /// Write the fitted height, pitch and roll into this rover.toml's `[camera.mount]`.
    #[arg(long, value_name = "ROVER_TOML")]
    pub write: Option<PathBuf>,
    /// Print the estimate as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// rover.toml whose `[camera.realsense]` a realsense source uses (as `record --config`);
    /// default: the `--write` file, if given.
    #[arg(long, value_name = "ROVER_TOML")]
    pub config: Option<PathBuf>,
}

/// Sets `[camera.mount]` z_m / pitch_deg / roll_deg in `path`, keeping everything else,
/// after checking the result is still a valid rover.toml; replaces the file atomically.
fn write_mount(path: &Path, m: &MountEstimate) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--write {}", path.display()))?;
    let mut doc: toml_edit::DocumentMut = text.parse().with_context(|| format!("{}: not TOML", path.display()))?;
    let camera = doc.entry("camera").or_insert(toml_edit::table()).as_table_mut().with_context(|| format!("{}: camera is not a table", path.display()))?;
    let mount = camera.entry("mount").or_insert(toml_edit::table()).as_table_mut().with_context(|| format!("{}: camera.mount is not a table", path.display()))?;
    let round = |v: f32, places: i32| ((v as f64) * 10f64.powi(places)).round() / 10f64.powi(places);
    mount["z_m"] = toml_edit::value(round(m.height_m, 4));
    mount["pitch_deg"] = toml_edit::value(round(m.pitch_deg, 2));
    mount["roll_deg"] = toml_edit::value(round(m.roll_deg, 2));
    let out = doc.to_string();
    let checked = rover_agent::config::RoverConfig::parse(&out, path)?;
    checked.camera.validate().map_err(|e| e.within("camera").in_file(path.display()))?;
    let tmp = path.with_extension("toml.calibrating");
    std::fs::write(&tmp, &out).with_context(|| tmp.display().to_string())?;
    std::fs::rename(&tmp, path).with_context(|| format!("replacing {}", path.display()))?;
    Ok(())
}

/// Runs `rover-agent calibrate-mount`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.frames == 0 {
        bail!("--frames must be > 0");
    }
    let camera = super::record::camera_config(args.config.as_deref().or(args.write.as_deref()))?;
    let mut source = super::record::open_source(&args.source, 30.0, Pacing::AsFastAsPossible, &camera)?;
    let (mut seen, mut fits) = (0u64, Vec::new());
    while seen < args.frames {
        let Some(frame) = source.next_frame().with_context(|| format!("--source {}", args.source))? else { break };
        seen += 1;
        if let Some(f) = fit_floor_in_depth(&frame.depth, &frame.intrinsics) {
            fits.push(f);
        }
    }
    let Some(m) = combine(&fits) else {
        bail!("--source {}: no floor found in {seen} frames (point the camera at flat, open floor)", args.source);
    };
    if args.json {
        println!("{}", serde_json::json!({ "frames_read": seen, "estimate": m }));
    } else {
        println!("mount fitted from {} of {seen} frames (floor RMS {:.1} mm):", m.frames, m.floor_rms_m * 1000.0);
        println!("  z_m       = {:.4}  ± {:.4} m", m.height_m, m.height_sigma_m);
        println!("  pitch_deg = {:.2}  ± {:.2}°", m.pitch_deg, m.pitch_sigma_deg);
        println!("  roll_deg  = {:.2}  ± {:.2}°", m.roll_deg, m.roll_sigma_deg);
        println!("(x_m, y_m and yaw_deg cannot be seen from the floor: measure them)");
    }
    if (m.frames as u64) * 2 < seen {
        eprintln!("warning: only {} of {seen} frames showed enough floor; check the view", m.frames);
    }
    if let Some(path) = &args.write {
        write_mount(path, &m)?;
        eprintln!("wrote [camera.mount] z_m, pitch_deg, roll_deg into {}", path.display());
    }
    Ok(())
}
