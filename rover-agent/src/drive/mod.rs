//! Drive backends (sim, log, serial) and the command watchdog in front of them.
//!
//! A backend only moves motors; deciding *what* to apply (ordering, expiry,
//! the stop-when-commands-stop watchdog) is the sans-IO rover session's job in
//! `protocol::session`, so every backend gets the same safety logic.

use protocol::messages::Twist;

/// Errors from a drive backend.
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    #[error("drive {backend}: {detail}")]
    Io { backend: &'static str, detail: String },
}

/// Something that turns a Twist into wheel motion.
pub trait DriveBackend: Send {
    /// Short name for logs ("sim", "log", "serial").
    fn name(&self) -> &'static str;
    /// Commands the motors; `now_us` is the rover clock. Called at least at
    /// the command rate, and with [`Twist::STOP`] when the watchdog trips.
    fn apply(&mut self, twist: Twist, now_us: u64) -> Result<(), DriveError>;
}
