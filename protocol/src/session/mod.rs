//! Sans-IO link session state machines, driven by an injected clock.
//!
//! The QUIC layers in `rover_agent::link` and `ground_station::link` own the
//! sockets and move bytes; every decision about *what* to do lives here, as
//! plain state machines fed events and the current time (`now_us`, the
//! caller's monotonic clock). That keeps the safety logic (command ordering and expiry, the drive
//! watchdog, staleness) testable on a virtual clock, without sockets.
//!
//! - [`ClockSync`]: Ping/Pong clock-offset estimation (both sides).
//! - [`Backoff`]: capped exponential reconnect delays.
//! - [`RoverSession`]: handshake, command acceptance, the watchdog, frame
//!   pacing (latest frame wins, given up past the deadline) and degradation
//!   (from send times and the station's arrival reports), and each frame's
//!   codec and carrier.
//! - [`StationSession`]: handshake, frame admission, which frame the
//!   processor takes and when, command issue/repeat, stale-frame stops.
//! - [`loss_tolerant`] (feature `quic`): a congestion-controller wrapper that
//!   does not take random radio loss for congestion.
//! - [`delivery_rate`] (feature `quic`): the congestion controller for the
//!   frame flow, BBR's path model without its ProbeRTT stalls.
//! - [`pki`] (feature `quic`): checks a pairing identity can work (chain,
//!   role, names, expiry, key) before any handshake is tried.
//!
//! One file per part: `clock_sync` ([`ClockSync`], [`answer_ping`]),
//! `backoff` ([`Backoff`]), `degradation` ([`DegradeLevel`],
//! [`DegradePolicy`]: the ladder and when to move on it), `rover`
//! ([`RoverSession`] and its types; its config in `rover/config.rs`, each
//! frame's [`FrameSend`] in `rover/frame_send.rs`) and `station`
//! ([`StationSession`], [`StationSessionConfig`]; the processor's
//! [`FrameJob`]s in `station/jobs.rs`), all re-exported
//! here. This module keeps [`SessionError`] and the warning both ends share.

#[cfg(feature = "quic")]
pub mod delivery_rate;
#[cfg(feature = "quic")]
pub mod loss_tolerant;
#[cfg(feature = "quic")]
pub mod pki;
#[cfg(feature = "quic")]
pub mod quic;

mod backoff;
mod clock_sync;
mod degradation;
mod rover;
mod station;
#[cfg(test)]
mod tests;

pub use backoff::Backoff;
pub use clock_sync::{answer_ping, ClockSync};
pub use degradation::{DegradeLevel, DegradePolicy};
pub use rover::{
    CommandReject, DriveOutput, FrameAction, FrameCarriage, FrameCarrier, FrameSend, FrameTransport, PathInfo, RoverLinkState, RoverSession,
    RoverSessionConfig,
};
pub use station::{FrameJob, FrameVerdict, JobOutcome, SkipReason, Skipped, StationSession, StationSessionConfig};

use crate::config::ConfigError;
use crate::messages::PROTOCOL_VERSION;

/// Errors a session reports: protocol violations and bad configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("invalid config: {0}")]
    Config(#[from] ConfigError),
    #[error("peer speaks protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    Version { got: u16 },
    #[error("station rejected us: {0}")]
    Rejected(String),
    #[error("{0} arrived in the wrong state ({1})")]
    Unexpected(&'static str, &'static str),
    #[error("pong does not answer our ping: {0}")]
    BadPong(&'static str),
    #[error("bad hello: {0}")]
    BadHello(String),
}

/// Watchdog timeouts above this draw a warning: at 1 m/s that is half a metre driven blind.
pub const SAFE_COMMAND_TIMEOUT_MS: u64 = 500;

/// The warning for a watchdog timeout far from safe (either end's config may set it).
fn command_timeout_warning(ms: u64) -> Option<String> {
    (ms > SAFE_COMMAND_TIMEOUT_MS)
        .then(|| format!("command_timeout_ms = {ms}: a rover keeps driving that long on its last command after the link dies (default 250)"))
}
