//! Timing and safety parameters of the rover's side of the link
//! ([`RoverSessionConfig`]), their defaults and checks.

use serde::{Deserialize, Serialize};

use crate::config::{in_range, ConfigError};
use crate::session::{command_timeout_warning, DegradePolicy};

/// Timing and safety parameters of the rover's side of the link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoverSessionConfig {
    /// Stop the motors when no valid command arrived for this long (ms).
    pub command_timeout_ms: u64,
    /// Reject commands whose expiry lies further ahead than this (ms): guards
    /// against a wrong clock offset keeping a command alive.
    pub max_command_ttl_ms: u64,
    /// Stop when the camera delivered no frame for this long (ms).
    pub camera_stall_ms: u64,
    /// A frame not written into the transport within this long, or (on a
    /// stream) not fully acknowledged by the station within it, is given up
    /// (ms): it would be stale on arrival.
    pub frame_deadline_ms: u64,
    /// Clock-offset ping interval (ms).
    pub ping_interval_ms: u64,
    /// Telemetry interval (ms).
    pub telemetry_interval_ms: u64,
    /// Give up a connection whose handshake takes longer than this (ms).
    pub handshake_timeout_ms: u64,
    /// A connection that brought nothing from the station for this long (ms) is
    /// given up and redialed: the station sends commands at ≥ 20 Hz and pings,
    /// so this silence means it is gone. Without it a crashed station is noticed
    /// only at the idle timeout, and after quinn's probe backoff.
    pub link_silence_ms: u64,
    /// A dial attempt the station has not answered at all within this (ms) is
    /// given up and made afresh (the handshake may then take up to
    /// `handshake_timeout_ms`).
    pub dial_answer_ms: u64,
    /// First reconnect delay (ms); doubles per failure up to `reconnect_max_ms`.
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    /// Commands faster than this are refused as invalid (m/s), whatever the station says.
    pub max_linear_mps: f32,
    /// Turn rates above this are refused as invalid (rad/s).
    pub max_angular_radps: f32,
    /// Degradation ladder when the link cannot carry the frames.
    pub degrade: DegradePolicy,
}

impl Default for RoverSessionConfig {
    fn default() -> Self {
        RoverSessionConfig {
            command_timeout_ms: 250,
            max_command_ttl_ms: 1000,
            camera_stall_ms: 500,
            frame_deadline_ms: 250,
            ping_interval_ms: 250,
            telemetry_interval_ms: 200,
            handshake_timeout_ms: 2000,
            link_silence_ms: 1000,
            dial_answer_ms: 400,
            reconnect_min_ms: 100,
            reconnect_max_ms: 500,
            max_linear_mps: 2.0,
            max_angular_radps: 3.0,
            degrade: DegradePolicy::default(),
        }
    }
}

impl RoverSessionConfig {
    /// Checks every value; keys are relative to the `session` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("command_timeout_ms", self.command_timeout_ms, 20, 5000)?;
        in_range("max_command_ttl_ms", self.max_command_ttl_ms, self.command_timeout_ms, 10_000)?;
        in_range("camera_stall_ms", self.camera_stall_ms, 50, 60_000)?;
        in_range("frame_deadline_ms", self.frame_deadline_ms, 10, 10_000)?;
        in_range("ping_interval_ms", self.ping_interval_ms, 10, 10_000)?;
        in_range("telemetry_interval_ms", self.telemetry_interval_ms, 10, 60_000)?;
        in_range("handshake_timeout_ms", self.handshake_timeout_ms, 100, 60_000)?;
        in_range("link_silence_ms", self.link_silence_ms, 100, 60_000)?;
        in_range("dial_answer_ms", self.dial_answer_ms, 50, self.handshake_timeout_ms)?;
        in_range("reconnect_min_ms", self.reconnect_min_ms, 1, 60_000)?;
        in_range("reconnect_max_ms", self.reconnect_max_ms, self.reconnect_min_ms, 600_000)?;
        for (name, v) in [("max_linear_mps", self.max_linear_mps), ("max_angular_radps", self.max_angular_radps)] {
            if !(v.is_finite() && v > 0.0 && v <= 50.0) {
                return Err(ConfigError::new(name, format!("must be in (0, 50] (got {v})")));
            }
        }
        self.degrade.validate().map_err(|e| e.within("degrade"))
    }

    /// Valid values that are far from safe, in words (for `--check-config` and start-up logs).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        w.extend(command_timeout_warning(self.command_timeout_ms));
        if self.camera_stall_ms > 1000 {
            w.push(format!("camera_stall_ms = {}: the rover drives that long on a frozen camera (default 500)", self.camera_stall_ms));
        }
        if self.max_command_ttl_ms > 2000 {
            w.push(format!("max_command_ttl_ms = {}: commands stamped by a wrong clock offset live that long (default 1000)", self.max_command_ttl_ms));
        }
        if self.max_linear_mps > 3.0 {
            w.push(format!("max_linear_mps = {}: faster than a small rover can stop within its camera's range", self.max_linear_mps));
        }
        w
    }
}
