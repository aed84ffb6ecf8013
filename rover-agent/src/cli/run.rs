//! `rover-agent run`: stream frames to the station and drive on its commands.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::drive::{open_backend, DriveBackend, DriveConfig};
use crate::link::{load_config, run_agent, AgentConfig};
use crate::source::{FrameSource, Pacing};

/// Arguments of `rover-agent run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Rover config (TOML: `[link]`, optional `[drive]` and `[sim]`; see deploy/rover.toml).
    #[arg(long, default_value = "rover.toml")]
    pub config: PathBuf,
    /// Validate the config (including that the TLS files load) and exit.
    #[arg(long)]
    pub check_config: bool,
    /// Frame source: `realsense` (needs the `realsense` feature), `replay FILE`
    /// (a capture from `rover-agent record`), `sim` (the built-in simulator) or
    /// `synthetic` (a D435-like test pattern, 848×480 @ 30 fps).
    #[arg(long, num_args = 1..=2, value_names = ["KIND", "FILE"], default_values = ["realsense"])]
    pub camera: Vec<String>,
    /// Replay pacing: real-time or as-fast-as-possible.
    #[arg(long, default_value = "real-time")]
    pub pacing: Pacing,
    /// Drive backend: `log [PATH]` (JSON lines; `-` = stdout, the default),
    /// `serial [PORT]` (baud from `[drive]` or 115200) or `sim`. Without it the
    /// `[drive]` table of the config decides.
    #[arg(long, num_args = 1..=2, value_names = ["KIND", "ARG"])]
    pub drive: Option<Vec<String>>,
    /// World for `--camera sim`: a bundled name or a world TOML file.
    #[arg(long, default_value = "indoor_three")]
    pub world: String,
}

/// The `[drive]` and `[sim]` tables of rover.toml (the `[link]` table is [`AgentConfig`]).
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Rest {
    #[serde(default)]
    drive: Option<DriveConfig>,
    #[serde(default)]
    sim: Option<crate::sim::SimConfig>,
    #[serde(default, rename = "link")]
    _link: Option<toml::Value>,
}

fn load(path: &Path) -> anyhow::Result<(AgentConfig, Rest)> {
    let link = load_config(path)?;
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    let rest: Rest = toml::from_str(&text).with_context(|| path.display().to_string())?;
    link.validate().with_context(|| format!("{}: [link]", path.display()))?;
    if let Some(d) = &rest.drive {
        d.validate().with_context(|| format!("{}: [drive]", path.display()))?;
    }
    if let Some(s) = &rest.sim {
        s.validate().with_context(|| format!("{}: [sim]", path.display()))?;
    }
    Ok((link, rest))
}

fn drive_config(args: &Args, rest: &Rest) -> anyhow::Result<DriveConfig> {
    let Some(d) = &args.drive else {
        let stdout = DriveConfig::Log { path: "-".into(), max_bytes: crate::drive::log::default_max_bytes(), keep: crate::drive::log::default_keep() };
        return Ok(rest.drive.clone().unwrap_or(stdout));
    };
    let arg = d.get(1).map(PathBuf::from);
    Ok(match d[0].as_str() {
        "log" => {
            // The config's rotation limits hold for a log named on the command line too.
            let (max_bytes, keep) = match &rest.drive {
                Some(DriveConfig::Log { max_bytes, keep, .. }) => (*max_bytes, *keep),
                _ => (crate::drive::log::default_max_bytes(), crate::drive::log::default_keep()),
            };
            DriveConfig::Log { path: arg.unwrap_or_else(|| "-".into()), max_bytes, keep }
        }
        "serial" => {
            let baud = match &rest.drive {
                Some(DriveConfig::Serial { baud, .. }) => *baud,
                _ => crate::drive::serial::default_baud(),
            };
            let port = match (arg, &rest.drive) {
                (Some(p), _) => p,
                (None, Some(DriveConfig::Serial { port, .. })) => port.clone(),
                (None, _) => anyhow::bail!("--drive serial needs a PORT (or [drive] kind = \"serial\" in the config)"),
            };
            DriveConfig::Serial { port, baud }
        }
        "sim" => DriveConfig::Sim,
        other => anyhow::bail!("--drive {other:?}: expected log, serial or sim"),
    })
}

/// Runs `rover-agent run`.
pub fn run(args: Args) -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let (link, rest) = load(&args.config)?;
    let drive_cfg = drive_config(&args, &rest)?;
    drive_cfg.validate()?;
    let kind = args.camera[0].as_str();
    let file = args.camera.get(1).map(PathBuf::from);
    let (source, drive): (Box<dyn FrameSource>, Box<dyn DriveBackend>) = match kind {
        "sim" => {
            let world = if Path::new(&args.world).exists() {
                crate::sim::world::World::load(Path::new(&args.world))?
            } else {
                crate::sim::world::World::bundled(&args.world)?
            };
            let mut cfg = rest.sim.unwrap_or_default();
            // A rover agent runs against the wall clock: no lock-step with the station.
            cfg.timing.lockstep = false;
            cfg.timing.realtime = true;
            let handle = crate::sim::SharedSim::new(crate::sim::Sim::new(world, cfg)?);
            let drive: Box<dyn DriveBackend> = match drive_cfg {
                DriveConfig::Sim => Box::new(crate::drive::sim::SimDrive::new(handle.clone())),
                other => open_backend(&other)?,
            };
            (Box::new(crate::source::sim::SimCamera::new(handle)), drive)
        }
        other => {
            anyhow::ensure!(drive_cfg != DriveConfig::Sim, "--drive sim needs --camera sim (the simulated rover is shared)");
            let source: Box<dyn FrameSource> = match other {
                "replay" => {
                    let f = file.context("--camera replay needs a FILE")?;
                    Box::new(crate::source::ReplaySource::open(&f, args.pacing).with_context(|| f.display().to_string())?)
                }
                "synthetic" => Box::new(crate::source::synthetic::SyntheticSource::new(Default::default())?),
                #[cfg(feature = "realsense")]
                "realsense" => {
                    // `--camera realsense FILE` plays a librealsense .bag instead of the live camera.
                    let mut p = crate::source::realsense::RealsenseParams::default();
                    if let Some(f) = file {
                        p.playback_file = Some(f);
                        p.real_time = args.pacing == Pacing::RealTime;
                    }
                    Box::new(crate::source::realsense::RealsenseSource::open(p)?)
                }
                #[cfg(not(feature = "realsense"))]
                "realsense" => anyhow::bail!("--camera realsense: this build has no RealSense support (build with --features realsense)"),
                other => anyhow::bail!("--camera {other:?}: expected realsense, replay FILE, sim or synthetic"),
            };
            (source, open_backend(&drive_cfg)?)
        }
    };
    let warnings = link.warnings();
    if args.check_config {
        for w in &warnings {
            println!("{}: warning: [link].{w}", args.config.display());
        }
        println!("{}: config OK (camera {kind}, drive {})", args.config.display(), drive.name());
        return Ok(());
    }
    for w in &warnings {
        tracing::warn!(config = %args.config.display(), "[link].{w}");
    }
    // A panic anywhere (a link task, the source thread) latches the drive to stop.
    crate::drive::thread::install_panic_stop();
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    let summary = rt.block_on(async {
        // Installed before the agent starts: SIGTERM (systemctl stop), SIGINT and
        // SIGHUP all end the run through its stop path, never by default action.
        let shutdown = shutdown_signal().context("installing signal handlers")?;
        run_agent(link, source, drive, shutdown).await.map_err(anyhow::Error::from)
    })?;
    eprintln!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// Completes on the first SIGTERM, SIGINT or SIGHUP (logged by name).
fn shutdown_signal() -> std::io::Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    let mut hup = signal(SignalKind::hangup())?;
    Ok(async move {
        let name = tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
            _ = hup.recv() => "SIGHUP",
        };
        tracing::info!(signal = name, "stopping the rover and shutting down");
    })
}
