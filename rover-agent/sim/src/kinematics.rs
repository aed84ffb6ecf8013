//! Differential-drive rover kinematics with velocity and acceleration limits.

use protocol::config::ConfigError;
use serde::{Deserialize, Serialize};

/// The simulated rover's body and drive limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoverSpec {
    /// Footprint rectangle, centred on the rover origin (m).
    pub length_m: f32,
    pub width_m: f32,
    pub max_linear_mps: f32,
    pub max_angular_radps: f32,
    pub max_linear_accel_mps2: f32,
    pub max_angular_accel_radps2: f32,
    /// Highest step the wheels climb; a taller step is a collision.
    pub max_step_m: f32,
    /// Steepest slope the rover climbs or descends (deg); steeper ground stops
    /// it like a wall (pitch or roll of the body past this).
    pub max_slope_deg: f32,
}

impl Default for RoverSpec {
    fn default() -> Self {
        RoverSpec {
            length_m: 0.4,
            width_m: 0.4,
            max_linear_mps: 0.6,
            max_angular_radps: 1.5,
            max_linear_accel_mps2: 1.0,
            max_angular_accel_radps2: 4.0,
            max_step_m: 0.04,
            max_slope_deg: 25.0,
        }
    }
}

impl RoverSpec {
    /// Checks every value; keys are relative to the `rover` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (v, what) in [
            (self.length_m, "length_m"),
            (self.width_m, "width_m"),
            (self.max_linear_mps, "max_linear_mps"),
            (self.max_angular_radps, "max_angular_radps"),
            (self.max_linear_accel_mps2, "max_linear_accel_mps2"),
            (self.max_angular_accel_radps2, "max_angular_accel_radps2"),
            (self.max_step_m, "max_step_m"),
            (self.max_slope_deg, "max_slope_deg"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(what, format!("must be > 0 (got {v})")));
            }
        }
        if self.max_slope_deg >= 90.0 {
            return Err(ConfigError::new("max_slope_deg", format!("must be below 90 (got {})", self.max_slope_deg)));
        }
        Ok(())
    }
}

/// Rover state: world pose and wheel-implied body velocities.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DiffDrive {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Current forward speed (m/s) and turn rate (rad/s).
    pub v: f64,
    pub w: f64,
}

fn approach(cur: f64, target: f64, max_delta: f64) -> f64 {
    cur + (target - cur).clamp(-max_delta, max_delta)
}

impl DiffDrive {
    /// Advances `dt` seconds towards the commanded (v, w), within the limits.
    pub fn step(&mut self, spec: &RoverSpec, cmd_v: f32, cmd_w: f32, dt: f64) {
        let tv = (cmd_v as f64).clamp(-spec.max_linear_mps as f64, spec.max_linear_mps as f64);
        let tw = (cmd_w as f64).clamp(-spec.max_angular_radps as f64, spec.max_angular_radps as f64);
        let v0 = self.v;
        let w0 = self.w;
        self.v = approach(self.v, tv, spec.max_linear_accel_mps2 as f64 * dt);
        self.w = approach(self.w, tw, spec.max_angular_accel_radps2 as f64 * dt);
        // Trapezoidal integration of the speeds; midpoint heading for the translation.
        let v = 0.5 * (v0 + self.v);
        let w = 0.5 * (w0 + self.w);
        let mid = self.yaw + 0.5 * w * dt;
        self.x += v * dt * mid.cos();
        self.y += v * dt * mid.sin();
        self.yaw = wrap_angle(self.yaw + w * dt);
    }
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn acceleration_is_limited() {
        let spec = RoverSpec::default();
        let mut d = DiffDrive::default();
        d.step(&spec, 10.0, 0.0, 0.1);
        assert!((d.v - 0.1).abs() < 1e-9, "1 m/s² for 0.1 s: {}", d.v);
        for _ in 0..20 {
            d.step(&spec, 10.0, 0.0, 0.1);
        }
        assert!((d.v - spec.max_linear_mps as f64).abs() < 1e-6, "speed capped: {}", d.v);
    }

    #[test]
    fn straight_line_and_turn_in_place() {
        let spec = RoverSpec { max_linear_accel_mps2: 100.0, max_angular_accel_radps2: 100.0, ..Default::default() };
        let mut d = DiffDrive::default();
        for _ in 0..100 {
            d.step(&spec, 0.5, 0.0, 0.01);
        }
        assert!((d.x - 0.5).abs() < 0.01 && d.y.abs() < 1e-9, "{d:?}");
        let (x, y) = (d.x, d.y);
        for _ in 0..100 {
            d.step(&spec, 0.0, 1.0, 0.01);
        }
        assert!((d.yaw - 1.0).abs() < 0.05, "{d:?}");
        assert!((d.x - x).abs() < 0.01 && (d.y - y).abs() < 0.01, "turning in place does not translate");
    }

    #[test]
    fn arc_follows_the_turn_direction() {
        let spec = RoverSpec::default();
        let mut d = DiffDrive::default();
        for _ in 0..200 {
            d.step(&spec, 0.3, 0.5, 0.01);
        }
        assert!(d.y > 0.0 && d.yaw > 0.0, "positive angular turns left: {d:?}");
    }

    #[test]
    fn wrap_keeps_angles_in_range() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-9);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
