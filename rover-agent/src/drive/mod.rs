//! Drive backends (sim, log, serial) and the command watchdog in front of them.
//!
//! A backend only moves motors; deciding *what* to apply (ordering, expiry,
//! the stop-when-commands-stop watchdog) is the sans-IO rover session's job in
//! `protocol::session`, so every backend gets the same safety logic.

pub mod log;
pub mod serial;
pub mod tee;
#[cfg(feature = "sim")]
pub mod sim;
pub mod thread;

use std::path::PathBuf;
use std::sync::Arc;

use protocol::messages::{DriveState, Pose2D, SteerReason, Twist};
use serde::{Deserialize, Serialize};

/// Errors from a drive backend.
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    #[error("drive {backend}: {detail}")]
    Io { backend: &'static str, detail: String },
}

/// Why the link applies a twist: which command (if any) and the drive state.
/// Backends that record (the log drive) write it; motors ignore it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ApplyInfo {
    pub state: Option<DriveState>,
    pub command_sequence: Option<u64>,
    pub frame_sequence: Option<u64>,
    pub reason: Option<SteerReason>,
    /// When this twist stops being valid on its own (rover clock, µs); None
    /// for stops. The serial drive sends it as the line's time-to-live.
    pub valid_until_us: Option<u64>,
}

/// The drive's newest wheel odometry, if fresh: the agent attaches it to
/// frames that carry none of their own (a real camera), for the station's tracker.
pub type OdometryFeed = Arc<dyn Fn() -> Option<Pose2D> + Send + Sync>;

/// Something that turns a Twist into wheel motion.
pub trait DriveBackend: Send {
    /// Short name for logs ("sim", "log", "serial").
    fn name(&self) -> &'static str;
    /// Commands the motors; `now_us` is the rover clock. Called at least at
    /// the command rate, and with [`Twist::STOP`] when the watchdog trips.
    fn apply(&mut self, twist: Twist, now_us: u64) -> Result<(), DriveError>;
    /// Like [`Self::apply`], with the link's reason for it. The default ignores `info`.
    fn apply_with(&mut self, twist: Twist, now_us: u64, info: &ApplyInfo) -> Result<(), DriveError> {
        let _ = info;
        self.apply(twist, now_us)
    }
    /// Wheel odometry, for a backend whose motors report it (the serial drive). Default: none.
    fn odometry_feed(&self) -> Option<OdometryFeed> {
        None
    }
}

/// Which drive backend `rover-agent run` uses (the `[drive]` table of rover.toml).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DriveConfig {
    /// JSON lines of every applied command, flushed per line.
    Log {
        /// File to append to; `-` writes to stdout.
        path: PathBuf,
        /// Rotate the file before it passes this many bytes (see [`log::LogLimits`]).
        #[serde(default = "log::default_max_bytes")]
        max_bytes: u64,
        /// Rotated files kept (`PATH.1` … `PATH.keep`).
        #[serde(default = "log::default_keep")]
        keep: u32,
    },
    /// The `V <linear_mps> <angular_radps> <ttl_ms>` line protocol on a serial port (see [`serial`]).
    Serial {
        /// Serial device (e.g. /dev/ttyACM0, /dev/ttyUSB0, or a pty).
        port: PathBuf,
        /// Baud rate (8N1, no flow control).
        #[serde(default = "serial::default_baud")]
        baud: u32,
    },
    /// The simulator's kinematic rover (`rover_agent::drive::sim`, when built).
    Sim,
}

impl DriveConfig {
    pub fn validate(&self) -> Result<(), DriveError> {
        match self {
            DriveConfig::Log { path, .. } if path.as_os_str().is_empty() => {
                Err(DriveError::Io { backend: "log", detail: "path must not be empty".into() })
            }
            DriveConfig::Log { max_bytes, keep, .. } => log::LogLimits { max_bytes: *max_bytes, keep: *keep }.validate(),
            DriveConfig::Serial { baud, .. } if !serial::BAUDS.contains(baud) => {
                Err(DriveError::Io { backend: "serial", detail: format!("unsupported baud {baud} (one of {:?})", serial::BAUDS) })
            }
            _ => Ok(()),
        }
    }
}

/// Opens the backend a config names. `sim` is refused here: the simulator's
/// drive shares state with the simulated camera, so its caller builds both.
pub fn open_backend(cfg: &DriveConfig) -> Result<Box<dyn DriveBackend>, DriveError> {
    cfg.validate()?;
    match cfg {
        DriveConfig::Log { path, max_bytes, keep } => {
            Ok(Box::new(log::LogDrive::open_with(path, log::LogLimits { max_bytes: *max_bytes, keep: *keep })?))
        }
        DriveConfig::Serial { port, baud } => Ok(Box::new(serial::SerialDrive::open(port, *baud)?)),
        DriveConfig::Sim => Err(DriveError::Io {
            backend: "sim",
            detail: "the sim drive comes with the sim camera; use `--camera sim --drive sim`".into(),
        }),
    }
}
