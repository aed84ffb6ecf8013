//! The degradation ladder ([`DegradeLevel`]) and the policy for stepping down
//! and back up it ([`DegradePolicy`]); [`super::RoverSession`] applies it.

use serde::{Deserialize, Serialize};

use crate::config::{in_range, ConfigError};
use crate::messages::CodecId;

/// One rung of the degradation ladder: how frames are sent at that level.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DegradeLevel {
    /// Keep every n-th pixel in each direction (1 = full resolution).
    pub decimation: u32,
    /// Codec override; `None` keeps the one the station asked for.
    pub codec: Option<CodecId>,
    /// Frame-rate cap (frames per second).
    pub max_fps: f32,
}

/// When to step down (degrade) and back up the ladder, from measured send times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DegradePolicy {
    /// Levels from best (first) to most degraded (last).
    pub levels: Vec<DegradeLevel>,
    /// Degrade when the smoothed send time exceeds this fraction of the frame interval.
    pub overload_fraction: f32,
    /// Recover when it stays below this fraction for `recover_hold_ms`.
    pub recover_fraction: f32,
    /// Minimum time between two steps down (ms): lets the last step take effect.
    pub degrade_hold_ms: u64,
    /// How long the link must look healthy before stepping back up (ms).
    pub recover_hold_ms: u64,
    /// A step up that is undone within `recover_hold_ms` was a failed probe:
    /// the next hold doubles, up to this many times `recover_hold_ms`, so a
    /// link that cannot carry the better level is not re-probed every few
    /// seconds (each probe costs a few late frames). 1 disables the backoff.
    pub max_recover_backoff: u32,
    /// Degrade when frames reach the station later than this after capture
    /// (ms, smoothed, from the station's timing reports on the rover clock),
    /// and step up only while they arrive within 70 % of it. The end-to-end
    /// check behind the send-time one: a slow link can hide in buffers past
    /// the agent. 0 disables.
    pub late_arrival_ms: u64,
}

impl Default for DegradePolicy {
    fn default() -> Self {
        DegradePolicy {
            levels: vec![
                DegradeLevel { decimation: 1, codec: None, max_fps: 30.0 },
                DegradeLevel { decimation: 2, codec: None, max_fps: 30.0 },
                DegradeLevel { decimation: 2, codec: Some(CodecId::DepthSensorPrecision), max_fps: 30.0 },
                DegradeLevel { decimation: 2, codec: Some(CodecId::DepthSensorPrecision), max_fps: 10.0 },
                DegradeLevel { decimation: 4, codec: Some(CodecId::DepthSensorPrecision), max_fps: 5.0 },
            ],
            overload_fraction: 0.8,
            recover_fraction: 0.2,
            degrade_hold_ms: 500,
            recover_hold_ms: 3000,
            max_recover_backoff: 8,
            late_arrival_ms: 100,
        }
    }
}

impl DegradePolicy {
    /// Checks every value; keys are relative to the `degrade` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.levels.is_empty() {
            return Err(ConfigError::new("levels", "must not be empty"));
        }
        for (i, l) in self.levels.iter().enumerate() {
            if !(1..=16).contains(&l.decimation) {
                return Err(ConfigError::new(format!("levels[{i}].decimation"), format!("must be in 1..=16 (got {})", l.decimation)));
            }
            if !(l.max_fps.is_finite() && l.max_fps > 0.0 && l.max_fps <= 1000.0) {
                return Err(ConfigError::new(format!("levels[{i}].max_fps"), format!("must be in (0, 1000] (got {})", l.max_fps)));
            }
        }
        in_range("late_arrival_ms", self.late_arrival_ms, 0, 10_000)?;
        in_range("max_recover_backoff", self.max_recover_backoff, 1, 64)?;
        let ok = |f: f32| f.is_finite() && f > 0.0 && f < 10.0;
        if !ok(self.overload_fraction) || !ok(self.recover_fraction) || self.recover_fraction >= self.overload_fraction {
            return Err(ConfigError::new(
                "recover_fraction",
                format!("need 0 < recover_fraction < overload_fraction < 10 (got {} and {})", self.recover_fraction, self.overload_fraction),
            ));
        }
        Ok(())
    }
}
