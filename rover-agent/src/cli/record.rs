//! `rover-agent record`: frames from a source into a crash-safe capture file.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use protocol::messages::CodecId;

use rover_agent::recording::{RecordingWriter, SyncPolicy};
use rover_agent::source::{FrameSource, Pacing, SourceError};

/// Arguments of `rover-agent record`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where frames come from: `synthetic[:WxH]`, `pcd:PATH` (file or folder),
    /// `replay:FILE` (a capture file), or `realsense[:FILE.bag|.db3]` (with the realsense feature).
    #[arg(long, default_value = "synthetic")]
    pub source: String,
    /// Capture file to create (an existing file is never overwritten).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Depth codec: raw16, lossless or sensor-precision.
    #[arg(long, default_value = "lossless")]
    pub codec: String,
    /// Stop after this many frames (default: until the source ends or Ctrl-C/kill).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Frame rate of sources that have none of their own (synthetic, PCD).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f32,
    /// Pacing of finite sources: real-time, fast or stepped.
    #[arg(long, default_value = "real-time")]
    pub pacing: Pacing,
    /// Force data to disk every N frames (a power cut loses at most N frames).
    #[arg(long, default_value_t = 1)]
    pub sync_every: u32,
    /// rover.toml whose `[camera.realsense]` (profile, preset, emitter, post-processing)
    /// and `[camera.mount]` a realsense source uses (default: librealsense's defaults
    /// and the default mount). Only the `[camera]` table is read; no pairing is needed.
    #[arg(long, value_name = "ROVER_TOML")]
    pub config: Option<PathBuf>,
}

/// The realsense settings of `config`'s `[camera]` table (checked), or the defaults.
pub fn camera_config(config: Option<&Path>) -> anyhow::Result<rover_agent::config::CameraConfig> {
    let Some(path) = config else { return Ok(Default::default()) };
    let text = link_io::config_file::read_text(path)?;
    let c = rover_agent::config::RoverConfig::parse(&text, path)?;
    c.camera.validate().map_err(|e| e.within("camera").in_file(path.display()))?;
    Ok(c.camera)
}

/// Opens the source named by `spec` (see [`Args::source`]); a realsense source
/// takes its settings from `camera` (`[camera.realsense]`, `[camera.mount]`).
pub fn open_source(spec: &str, fps: f32, pacing: Pacing, camera: &rover_agent::config::CameraConfig) -> anyhow::Result<Box<dyn FrameSource>> {
    let (kind, arg) = spec
        .split_once(':')
        .map_or((spec, None), |(k, a)| (k, Some(a)));
    Ok(match kind {
        "synthetic" => {
            let (width, height) = match arg {
                Some(s) => rover_agent::depth_file::parse_size(s)?,
                None => (848, 480),
            };
            let p = rover_agent::source::synthetic::SyntheticParams { width, height, fps, pacing, ..Default::default() };
            Box::new(rover_agent::source::synthetic::SyntheticSource::new(p)?)
        }
        "pcd" => {
            let path = arg.context("pcd source needs a path: pcd:PATH")?;
            Box::new(rover_agent::source::pcd::PcdSequence::open(path.as_ref(), Default::default(), fps, pacing)?)
        }
        "replay" => {
            let path = arg.context("replay source needs a file: replay:FILE")?;
            Box::new(rover_agent::source::ReplaySource::open(path.as_ref(), pacing)?)
        }
        #[cfg(feature = "realsense")]
        "realsense" => {
            let mut p = camera.realsense_params();
            p.playback_file = arg.map(PathBuf::from);
            p.real_time = pacing == Pacing::RealTime;
            Box::new(rover_agent::source::realsense::RealsenseSource::open(p)?)
        }
        #[cfg(not(feature = "realsense"))]
        "realsense" => {
            let _ = camera;
            anyhow::bail!("source {spec:?}: this build has no realsense support (build with --features realsense)")
        }
        _ => anyhow::bail!("unknown source {spec:?} (synthetic[:WxH], pcd:PATH, replay:FILE, realsense[:FILE])"),
    })
}

/// Runs `rover-agent record`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let codec = CodecId::from_name(&args.codec)
        .filter(|c| *c != CodecId::QuantizedPoints)
        .with_context(|| {
            format!(
                "--codec {:?}: use raw16, lossless or sensor-precision",
                args.codec
            )
        })?;
    let camera = camera_config(args.config.as_deref())?;
    let mut src = open_source(&args.source, args.fps, args.pacing, &camera)?;
    let info = src.info();
    let mut w = RecordingWriter::create(
        &args.out,
        &info,
        codec,
        SyncPolicy {
            every_frames: args.sync_every,
        },
    )?;
    eprintln!(
        "recording {} → {} ({}, {}x{})",
        args.source,
        args.out.display(),
        codec.name(),
        info.intrinsics.width,
        info.intrinsics.height
    );
    // Ctrl-C, SIGTERM or SIGHUP ends the recording with a clean close (the
    // end record), after the frame in hand; a second signal is not needed.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP] {
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    let t0 = Instant::now();
    let mut stalls = 0u32;
    while !matches!(args.frames, Some(n) if w.frames() >= n) && !stop.load(std::sync::atomic::Ordering::Relaxed) {
        match src.next_frame() {
            Ok(Some(f)) => {
                stalls = 0;
                w.append(&f)
                    .with_context(|| format!("frame {}", f.sequence))?;
            }
            Ok(None) => break,
            Err(SourceError::Stalled { timeout_ms, detail }) => {
                // The source restarts itself; keep waiting, but not forever.
                stalls += 1;
                eprintln!("camera stalled ({timeout_ms} ms: {detail}); waiting for frames");
                if stalls >= 10 {
                    w.finish()?;
                    anyhow::bail!("camera stalled {stalls} times in a row; recording stopped (frames so far are kept)");
                }
            }
            Err(e) => {
                // Frames already written stay readable; say where we stopped.
                w.finish()?;
                return Err(e).context("source failed; the frames recorded so far are intact");
            }
        }
    }
    let (frames, bytes) = (w.frames(), w.bytes());
    w.finish()?;
    eprintln!(
        "{frames} frames, {bytes} bytes in {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
