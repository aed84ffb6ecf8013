//! The `rover-agent run` program as a library call, so a test harness runs
//! exactly it: the checked config (`RoverConfig::load`), the command line's
//! overrides, the frame source and drive they name, the panic hook that stops
//! the motors, and the link until SIGTERM, SIGINT or SIGHUP.
//! The binary's `cli/run.rs` only adds logging set-up and printing.

use std::path::{Path, PathBuf};

use link_io::logging::LogFormat;
use protocol::config::ConfigError;

use crate::config::{CameraSource, CheckedRoverConfig, RoverConfig};
use crate::drive::{log, open_backend, serial, DriveBackend, DriveConfig, DriveError};
use crate::link::{run_agent_with, AgentError, RunSummary};
use crate::source::{FrameSource, Pacing, SourceError};

/// Options of `rover-agent run`; each one given overrides the config file.
#[derive(clap::Args, Debug, Clone)]
pub struct RunOptions {
    /// Rover config (TOML: `[link]`, optional `[drive]`, `[camera]` and `[sim]`; see deploy/rover.toml).
    #[arg(long, default_value = "rover.toml")]
    pub config: PathBuf,
    /// Validate the config (including that the TLS files load) and exit.
    #[arg(long)]
    pub check_config: bool,
    /// Frame source: `realsense [FILE.bag]` (needs the `realsense` feature),
    /// `replay FILE` (a capture from `rover-agent record`), `sim` (the
    /// simulator, needs the `sim` feature) or `synthetic` (a D435-like test
    /// pattern, 848×480 @ 30 fps). Default: `[camera]` of the config, else realsense.
    #[arg(long, num_args = 1..=2, value_names = ["KIND", "FILE"])]
    pub camera: Option<Vec<String>>,
    /// Replay pacing: real-time or as-fast-as-possible (default: `[camera] pacing`).
    #[arg(long)]
    pub pacing: Option<Pacing>,
    /// Drive backend: `log [PATH]` (JSON lines; `-` = stdout, the default),
    /// `serial [PORT]` (baud from `[drive]` or 115200) or `sim`. Without it the
    /// `[drive]` table of the config decides.
    #[arg(long, num_args = 1..=2, value_names = ["KIND", "ARG"])]
    pub drive: Option<Vec<String>>,
    /// World for `--camera sim`: a bundled name or a world TOML file (default: `[camera] world`).
    #[arg(long)]
    pub world: Option<String>,
    /// Log lines on stderr: `human` (colour only on a terminal) or `json` (one object per line).
    #[arg(long, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,
}

/// Why a run could not start or ended badly.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("{option}: {problem}")]
    Option { option: &'static str, problem: String },
    #[error("camera: {0}")]
    Source(#[from] SourceError),
    #[error("{path}: {detail}")]
    Replay { path: String, detail: String },
    #[error(transparent)]
    Drive(#[from] DriveError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("{what}: {detail}")]
    Io { what: &'static str, detail: String },
}

fn bad_option(option: &'static str, problem: impl Into<String>) -> RunError {
    RunError::Option { option, problem: problem.into() }
}

/// A run ready to start: the checked config with the overrides applied, and
/// the source and drive it names, opened.
pub struct PreparedRun {
    pub checked: CheckedRoverConfig,
    pub source: Box<dyn FrameSource>,
    pub drive: Box<dyn DriveBackend>,
    /// What feeds the link, for messages.
    pub camera: CameraSource,
}

impl PreparedRun {
    /// What `--check-config` prints: each warning, then that the config is OK.
    pub fn check_report(&self, config: &Path) -> String {
        let mut out = String::new();
        for w in self.checked.warnings() {
            out += &format!("{}: warning: {w}\n", config.display());
        }
        out + &format!("{}: config OK (camera {}, drive {})", config.display(), self.camera.name(), self.drive.name())
    }
}

/// Loads and checks the config, applies the overrides, opens source and drive.
pub fn prepare(opts: &RunOptions) -> Result<PreparedRun, RunError> {
    let checked = RoverConfig::load(&opts.config)?;
    let cfg = checked.config();
    let mut camera = cfg.camera.clone();
    if let Some(c) = &opts.camera {
        camera.source = CameraSource::from_name(&c[0])
            .ok_or_else(|| bad_option("--camera", format!("{:?}: expected realsense, replay FILE, sim or synthetic", c[0])))?;
        camera.file = c.get(1).map(PathBuf::from);
    }
    if let Some(p) = opts.pacing {
        camera.pacing = p;
    }
    if let Some(w) = &opts.world {
        camera.world = w.clone();
    }
    camera.validate_for_this_build().map_err(|e| match opts.camera {
        Some(_) => bad_option("--camera", e.problem),
        None => e.within("camera").in_file(opts.config.display()).into(),
    })?;
    let drive_cfg = drive_config(opts, cfg.drive.as_ref())?;
    drive_cfg.validate()?;
    let (source, drive): (Box<dyn FrameSource>, Box<dyn DriveBackend>) = match camera.source {
        CameraSource::Sim => open_sim(cfg, &camera.world, drive_cfg)?,
        other => {
            if drive_cfg == DriveConfig::Sim {
                return Err(bad_option("--drive", "sim needs --camera sim (the simulated rover is shared)"));
            }
            let source: Box<dyn FrameSource> = match other {
                CameraSource::Replay => {
                    let f = camera.file.as_deref().expect("validated: replay has a file");
                    Box::new(crate::source::ReplaySource::open(f, camera.pacing).map_err(|e| RunError::Replay { path: f.display().to_string(), detail: e.to_string() })?)
                }
                CameraSource::Synthetic => Box::new(crate::source::synthetic::SyntheticSource::new(Default::default())?),
                #[cfg(feature = "realsense")]
                CameraSource::Realsense => {
                    // `[camera.realsense]`, the mount; a `.bag` file plays a librealsense recording instead.
                    Box::new(crate::source::realsense::RealsenseSource::open(camera.realsense_params())?)
                }
                _ => unreachable!("validated: this build supports the source"),
            };
            (source, open_backend(&drive_cfg)?)
        }
    };
    Ok(PreparedRun { checked, source, drive, camera: camera.source })
}

#[cfg(feature = "sim")]
fn open_sim(cfg: &RoverConfig, world: &str, drive_cfg: DriveConfig) -> Result<(Box<dyn FrameSource>, Box<dyn DriveBackend>), RunError> {
    let sim_err = |e: rover_sim::SimError| bad_option("--world", e.to_string());
    let world = if Path::new(world).exists() {
        rover_sim::world::World::load(Path::new(world)).map_err(sim_err)?
    } else {
        rover_sim::world::World::bundled(world).map_err(sim_err)?
    };
    let mut sim_cfg = cfg.sim.clone().unwrap_or_default();
    // A rover agent runs against the wall clock: no lock-step with the station.
    sim_cfg.timing.lockstep = false;
    sim_cfg.timing.realtime = true;
    let handle = rover_sim::SharedSim::new(rover_sim::Sim::new(world, sim_cfg).map_err(sim_err)?);
    let drive: Box<dyn DriveBackend> = match drive_cfg {
        DriveConfig::Sim => Box::new(crate::drive::sim::SimDrive::new(handle.clone())),
        other => open_backend(&other)?,
    };
    Ok((Box::new(crate::source::sim::SimCamera::new(handle)), drive))
}

#[cfg(not(feature = "sim"))]
fn open_sim(_: &RoverConfig, _: &str, _: DriveConfig) -> Result<(Box<dyn FrameSource>, Box<dyn DriveBackend>), RunError> {
    unreachable!("validated: CameraConfig refuses sim without the sim feature")
}

fn drive_config(opts: &RunOptions, file: Option<&DriveConfig>) -> Result<DriveConfig, RunError> {
    let Some(d) = &opts.drive else {
        let stdout = DriveConfig::Log { path: "-".into(), max_bytes: log::default_max_bytes(), keep: log::default_keep() };
        return Ok(file.cloned().unwrap_or(stdout));
    };
    let arg = d.get(1).map(PathBuf::from);
    Ok(match d[0].as_str() {
        "log" => {
            // The config's rotation limits hold for a log named on the command line too.
            let (max_bytes, keep) = match file {
                Some(DriveConfig::Log { max_bytes, keep, .. }) => (*max_bytes, *keep),
                _ => (log::default_max_bytes(), log::default_keep()),
            };
            DriveConfig::Log { path: arg.unwrap_or_else(|| "-".into()), max_bytes, keep }
        }
        "serial" => {
            let baud = match file {
                Some(DriveConfig::Serial { baud, .. }) => *baud,
                _ => serial::default_baud(),
            };
            let port = match (arg, file) {
                (Some(p), _) => p,
                (None, Some(DriveConfig::Serial { port, .. })) => port.clone(),
                (None, _) => return Err(bad_option("--drive", "serial needs a PORT (or [drive] kind = \"serial\" in the config)")),
            };
            DriveConfig::Serial { port, baud }
        }
        "sim" => DriveConfig::Sim,
        other => return Err(bad_option("--drive", format!("{other:?}: expected log, serial or sim"))),
    })
}

/// Runs a prepared run until SIGTERM, SIGINT or SIGHUP (or the source ends).
/// A panic anywhere (a link task, the source thread) latches the drive to stop.
pub fn run(prepared: PreparedRun) -> Result<RunSummary, RunError> {
    crate::drive::thread::install_panic_stop();
    let (cfg, identity) = prepared.checked.into_parts();
    let rt = tokio::runtime::Runtime::new().map_err(|e| RunError::Io { what: "tokio runtime", detail: e.to_string() })?;
    rt.block_on(async {
        // Installed before the agent starts: SIGTERM (systemctl stop), SIGINT and
        // SIGHUP all end the run through its stop path, never by default action.
        let shutdown = shutdown_signal().map_err(|e| RunError::Io { what: "installing signal handlers", detail: e.to_string() })?;
        Ok(run_agent_with(cfg.link, identity, prepared.source, prepared.drive, shutdown).await?)
    })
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
