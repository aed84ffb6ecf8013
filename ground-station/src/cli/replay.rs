//! `ground-station replay FILE`: the station's pipeline, tracker and planner
//! over a capture file (`rover-agent record`), offline. Prints one JSON line
//! per frame on stdout; optionally serves the dashboard while it runs (as
//! fast as it goes, at the recorded pace, or a frame per Enter) and writes
//! what it saw and decided to MCAP. The same file and config give the same
//! lines on every run (the source clock drives the tracker).
//!
//! On the dashboard, STOP pauses the replay and Resume continues; a goal set
//! there is planned towards from the next frame.

use std::io::{BufRead, IsTerminal, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::json;

use ground_station::config::StationConfig;
use ground_station::dashboard::{Dashboard, DashboardConfig};
use ground_station::detect_and_plan::{DetectAndPlan, DetectAndPlanConfig};
use ground_station::foxglove_bridge::FoxgloveBridge;
use ground_station::live::LiveRovers;
use ground_station::processor::{FrameContext, FrameProcessor};
use protocol::messages::{CloudFrame, Hello, PROTOCOL_VERSION};
use rover_recording::{replay_gap, RecordingReader};

/// The rover id a replay is shown under.
const REPLAY_ROVER: &str = "replay";

/// How fast frames are replayed.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// As fast as the station processes them.
    Fast,
    /// At the recorded capture times.
    Realtime,
    /// One frame each time Enter is pressed (on stdin).
    Step,
}

/// Arguments of `ground-station replay`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A capture file written by `rover-agent record` (or by the agent's `--record`).
    pub file: PathBuf,
    /// Station config whose `[processor]` table to use (its `[link]` TLS files
    /// are not needed); the defaults without it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Pace::Fast)]
    pub pace: Pace,
    /// Capture → command latency the planner assumes (ms); a replay has no link to measure it.
    #[arg(long, default_value_t = 100.0)]
    pub latency_ms: f32,
    /// Serve the dashboard here while replaying (loopback; port 0 picks one).
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<SocketAddr>,
    /// Write what the station saw and decided to a new MCAP file in DIR.
    #[arg(long, value_name = "DIR")]
    pub record_mcap: Option<PathBuf>,
    /// No JSON lines (with --dashboard or --record-mcap).
    #[arg(long)]
    pub quiet: bool,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
}

fn processor_config(path: Option<&PathBuf>) -> anyhow::Result<DetectAndPlanConfig> {
    let Some(path) = path else { return Ok(DetectAndPlanConfig::default()) };
    let text = link_io::config_file::read_text(path)?;
    let c = StationConfig::parse(&text, path)?;
    c.processor.validate().map_err(|e| e.within("processor").in_file(path.display()))?;
    Ok(c.processor)
}

/// Runs `ground-station replay`.
pub fn run(args: Args) -> anyhow::Result<()> {
    link_io::logging::init(link_io::logging::LogFormat::Human);
    let pcfg = processor_config(args.config.as_ref())?;
    if !(args.latency_ms.is_finite() && args.latency_ms >= 0.0) {
        bail!("--latency-ms {}: must be ≥ 0", args.latency_ms);
    }
    let mut reader = RecordingReader::open(&args.file)?;
    let header = reader.header().clone();
    let file_len = std::fs::metadata(&args.file).map(|m| m.len()).unwrap_or(0);
    let mut processor = DetectAndPlan::new(pcfg).context("processor config")?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().context("tokio runtime")?;
    let live = LiveRovers::new("replay");
    let rover = live.connect(REPLAY_ROVER, &header.camera_model, None);
    let dashboard = match args.dashboard {
        Some(listen) => {
            let cfg = DashboardConfig { listen, ..DashboardConfig::default() };
            cfg.validate().map_err(|e| e.within("dashboard")).context("--dashboard")?;
            let d = rt.block_on(Dashboard::start(&cfg, None, live.clone()))?;
            eprintln!("dashboard http://{}/", d.local_addr());
            Some(d)
        }
        None => None,
    };
    let mcap = match &args.record_mcap {
        Some(dir) => {
            let b = rt.block_on(FoxgloveBridge::start(None, Some(dir)))?;
            eprintln!("recording {}", b.recording_path().map(|p| p.display().to_string()).unwrap_or_default());
            Some(b)
        }
        None => None,
    };
    let bar = ProgressBar::with_draw_target(Some(file_len), ProgressDrawTarget::stderr());
    bar.set_style(ProgressStyle::with_template("replay [{bar:30}] {bytes}/{total_bytes}, {msg}, {elapsed} ({eta} left)").expect("valid template").progress_chars("=> "));
    let mut out = std::io::stdout().lock();
    let mut stdin = std::io::stdin().lock();
    let (mut frames, mut prev, mut first_capture) = (0u64, None::<(Instant, u64)>, None::<u64>);
    let t0 = Instant::now();
    let mut operator = rover.operator.clone();
    while let Some(rec) = reader.next_record()? {
        if args.frames.is_some_and(|n| frames >= n) {
            break;
        }
        match args.pace {
            Pace::Fast => {}
            Pace::Realtime => {
                let now = Instant::now();
                let due = prev.map_or(now, |(d, c)| d + replay_gap(c, rec.capture_us));
                prev = Some((due, rec.capture_us));
                if let Some(w) = due.checked_duration_since(now) {
                    std::thread::sleep(w);
                }
            }
            Pace::Step => {
                let mut line = String::new();
                if stdin.read_line(&mut line).context("reading stdin (--pace step)")? == 0 {
                    break;
                }
            }
        }
        // The dashboard's STOP pauses; its goal goes to the planner.
        while operator.borrow_and_update().stop {
            std::thread::sleep(Duration::from_millis(50));
            prev = None;
        }
        if let Some(g) = operator.borrow().goal {
            processor.set_goal(g.point());
        }
        let hello = Hello {
            protocol_version: PROTOCOL_VERSION,
            rover_id: REPLAY_ROVER.into(),
            camera_model: header.camera_model.clone(),
            intrinsics: rec.intrinsics,
            extrinsics: rec.extrinsics,
            depth_unit_m: rec.depth_unit_m,
            codecs: vec![rec.codec],
        };
        let frame = CloudFrame {
            sequence: rec.sequence,
            capture_us: rec.capture_us,
            source_us: rec.capture_us,
            sent_us: rec.capture_us,
            codec: rec.codec,
            width: rec.width,
            height: rec.height,
            intrinsics: rec.intrinsics,
            odometry: rec.odometry,
            payload: rec.payload,
        };
        let ctx = FrameContext { hello, latency_s: args.latency_ms / 1000.0 };
        let d = processor.process(&frame, &ctx).with_context(|| format!("{}: frame {}", args.file.display(), frame.sequence))?;
        frames += 1;
        let view = d.view.clone().expect("DetectAndPlan always shows its frame");
        if !args.quiet {
            let line = json!({
                "sequence": frame.sequence,
                "capture_us": frame.capture_us,
                "ground": match &processor.report().ground {
                    ground_station::pipeline::GroundSurface::None => "none",
                    ground_station::pipeline::GroundSurface::Plane(_) => "plane",
                    ground_station::pipeline::GroundSurface::Zones(_) => "zones",
                },
                "plane": view.plane,
                "points": processor.report().points,
                "obstacles": view.obstacles,
                "moving": view.moving,
                "command": { "linear_mps": d.twist.linear_mps, "angular_radps": d.twist.angular_radps, "reason": d.reason },
                "plan": view.plan,
                "stage_ms": view.stage_ms,
            });
            writeln!(out, "{line}").context("writing to stdout")?;
        }
        if let Some(b) = &mcap {
            let first = *first_capture.get_or_insert(frame.capture_us);
            let at = SystemTime::UNIX_EPOCH + Duration::from_millis(header.created_unix_ms) + Duration::from_micros(frame.capture_us.saturating_sub(first));
            b.publish(REPLAY_ROVER, &view, at);
        }
        rover.frame_received(frame.payload.len());
        // No link: no latencies to show.
        rover.frame_processed(None, None, Some(view));
        bar.set_position(reader.offset());
        bar.set_message(format!("{frames} frames, {:.1} fps", frames as f64 / t0.elapsed().as_secs_f64().max(1e-3)));
    }
    bar.finish_and_clear();
    if let Some(damage) = reader.damage() {
        eprintln!("{}: {damage}; the {frames} frames before it were replayed", args.file.display());
    }
    eprintln!("{}: {frames} frames replayed in {:.1} s", args.file.display(), t0.elapsed().as_secs_f64());
    rt.block_on(async {
        if let Some(b) = mcap {
            b.shutdown().await?;
        }
        if let Some(d) = dashboard {
            if std::io::stderr().is_terminal() {
                eprintln!("replay done; the dashboard stays up until Ctrl-C");
                let _ = tokio::signal::ctrl_c().await;
            }
            d.shutdown().await;
        }
        anyhow::Ok(())
    })
}
