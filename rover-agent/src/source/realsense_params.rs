//! How the D435 is opened: stream mode, sensor options, post-processing and
//! the mount. Plain data, compiled in every build (the `[camera]` table of
//! rover.toml is checked even by a build without the `realsense` feature);
//! the `realsense` module does the opening.

use std::path::PathBuf;

use protocol::camera::Extrinsics;
use protocol::config::ConfigError;
use serde::{Deserialize, Serialize};

/// librealsense post-processing blocks to run on each depth frame (all off by default:
/// they change depth values and cost CPU on the rover).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PostProcessing {
    pub decimation: bool,
    pub spatial: bool,
    pub temporal: bool,
    pub hole_filling: bool,
}

/// How to open the camera or a recording. The `[camera.realsense]` table
/// holds the stream and sensor keys; the recording comes from `camera.file`
/// and `camera.pacing`, the mount from `[camera.mount]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealsenseParams {
    /// Depth stream size: 848×480 (default), 424×240, 640×480, 1280×720, …
    pub width: u32,
    pub height: u32,
    /// 30 (default), 6, 15, 60 or 90 fps (90 at 848×480 and below).
    pub fps: u32,
    /// IR emitter on (better depth on plain surfaces). `None` leaves the camera's setting.
    pub emitter: Option<bool>,
    /// librealsense visual preset number (e.g. 1 = default, 3 = high accuracy, 4 = high density).
    pub visual_preset: Option<f32>,
    /// Emitter (laser) power (mW, 0..=360 on a D435). `None` leaves the camera's setting.
    pub laser_power_mw: Option<f32>,
    /// Depth unit to ask the camera for (m); `None` keeps its own (0.001 on a D435).
    pub depth_unit_m: Option<f32>,
    pub post: PostProcessing,
    /// Watchdog: no frame within this is a stall.
    pub timeout_ms: u64,
    /// Play this librealsense recording (.bag or .db3) instead of a live camera.
    #[serde(skip)]
    pub playback_file: Option<PathBuf>,
    /// Playback at the recorded pace (true) or as fast as frames are taken (false).
    #[serde(skip)]
    pub real_time: bool,
    /// Camera mount on the rover.
    #[serde(skip)]
    pub extrinsics: Extrinsics,
}

impl Default for RealsenseParams {
    fn default() -> Self {
        RealsenseParams {
            width: 848,
            height: 480,
            fps: 30,
            emitter: None,
            visual_preset: None,
            laser_power_mw: None,
            depth_unit_m: None,
            post: PostProcessing::default(),
            timeout_ms: 1000,
            playback_file: None,
            real_time: true,
            extrinsics: Extrinsics::default(),
        }
    }
}

/// The D435's depth modes (width, height).
pub const D435_DEPTH_MODES: [(u32, u32); 7] = [(424, 240), (480, 270), (640, 360), (640, 480), (848, 480), (1280, 720), (256, 144)];
/// The D435's depth frame rates.
pub const D435_DEPTH_FPS: [u32; 7] = [6, 15, 30, 60, 90, 100, 300];

impl RealsenseParams {
    /// Checks every value; keys are those of `[camera.realsense]` (the mount's are `extrinsics.*`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !D435_DEPTH_MODES.contains(&(self.width, self.height)) {
            return Err(ConfigError::new("width", format!("{}x{} is not a D435 depth mode ({D435_DEPTH_MODES:?})", self.width, self.height)));
        }
        if !D435_DEPTH_FPS.contains(&self.fps) {
            return Err(ConfigError::new("fps", format!("{} is not a D435 depth rate ({D435_DEPTH_FPS:?})", self.fps)));
        }
        if self.timeout_ms < 50 {
            return Err(ConfigError::new("timeout_ms", format!("{} is too short (≥ 50)", self.timeout_ms)));
        }
        if let Some(u) = self.depth_unit_m {
            if !(u > 0.0 && u <= 0.01) {
                return Err(ConfigError::new("depth_unit_m", format!("{u} m is outside (0, 0.01]")));
            }
        }
        if let Some(mw) = self.laser_power_mw {
            if !(0.0..=360.0).contains(&mw) {
                return Err(ConfigError::new("laser_power_mw", format!("{mw} is outside 0..=360 mW")));
            }
        }
        if let Some(v) = self.visual_preset {
            if !(v.fract() == 0.0 && (0.0..=5.0).contains(&v)) {
                return Err(ConfigError::new("visual_preset", format!("{v} is not a preset number 0..=5")));
            }
        }
        self.extrinsics.validate().map_err(|e| ConfigError::new("extrinsics", e.to_string()))
    }
}

/// Where the camera sits on the rover (`[camera.mount]`): its position in the
/// rover frame (x forward, y left, z up from the ground, m) and its angles
/// (degrees: pitch positive looking down, roll positive clockwise seen from
/// behind, yaw positive to the left). `rover-agent` sends it to the station
/// in its Hello; the ground geometry depends on it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mount {
    pub x_m: f32,
    pub y_m: f32,
    pub z_m: f32,
    pub roll_deg: f32,
    pub pitch_deg: f32,
    pub yaw_deg: f32,
}

impl Default for Mount {
    fn default() -> Self {
        Mount::from(Extrinsics::default())
    }
}

impl From<Extrinsics> for Mount {
    fn from(e: Extrinsics) -> Self {
        // Rounded to 1e-4 degrees so the defaults read as written (10, not 10.000001).
        let deg = |r: f32| (r.to_degrees() * 1e4).round() / 1e4;
        Mount { x_m: e.x_m, y_m: e.y_m, z_m: e.height_m, roll_deg: deg(e.roll_rad), pitch_deg: deg(e.pitch_rad), yaw_deg: deg(e.yaw_rad) }
    }
}

impl Mount {
    pub fn extrinsics(&self) -> Extrinsics {
        Extrinsics {
            x_m: self.x_m,
            y_m: self.y_m,
            height_m: self.z_m,
            roll_rad: self.roll_deg.to_radians(),
            pitch_rad: self.pitch_deg.to_radians(),
            yaw_rad: self.yaw_deg.to_radians(),
        }
    }

    /// Checks every value; keys are those of `[camera.mount]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (k, v) in [("x_m", self.x_m), ("y_m", self.y_m), ("z_m", self.z_m), ("roll_deg", self.roll_deg), ("pitch_deg", self.pitch_deg), ("yaw_deg", self.yaw_deg)] {
            if !v.is_finite() {
                return Err(ConfigError::new(k, format!("must be finite, got {v}")));
            }
        }
        for (k, v) in [("x_m", self.x_m), ("y_m", self.y_m)] {
            if v.abs() > Extrinsics::MAX_OFFSET_M {
                return Err(ConfigError::new(k, format!("{v} m is more than {} m from the rover's centre", Extrinsics::MAX_OFFSET_M)));
            }
        }
        if !Extrinsics::HEIGHT_RANGE_M.contains(&self.z_m) {
            return Err(ConfigError::new("z_m", format!("{} m is outside {:?} m", self.z_m, Extrinsics::HEIGHT_RANGE_M)));
        }
        for (k, v) in [("roll_deg", self.roll_deg), ("pitch_deg", self.pitch_deg), ("yaw_deg", self.yaw_deg)] {
            if v.abs() > 180.0 {
                return Err(ConfigError::new(k, format!("{v}° is outside ±180°")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bad_value_is_named() {
        let cases: Vec<(fn(&mut RealsenseParams), &str)> = vec![
            (|p| p.width = 800, "width"),
            (|p| p.fps = 31, "fps"),
            (|p| p.timeout_ms = 10, "timeout_ms"),
            (|p| p.depth_unit_m = Some(0.5), "depth_unit_m"),
            (|p| p.laser_power_mw = Some(400.0), "laser_power_mw"),
            (|p| p.visual_preset = Some(2.5), "visual_preset"),
        ];
        RealsenseParams::default().validate().unwrap();
        for (f, key) in cases {
            let mut p = RealsenseParams::default();
            f(&mut p);
            assert_eq!(p.validate().unwrap_err().key, key);
        }
        let mounts: Vec<(fn(&mut Mount), &str)> = vec![
            (|m| m.x_m = f32::NAN, "x_m"),
            (|m| m.y_m = 20.0, "y_m"),
            (|m| m.z_m = 9.0, "z_m"),
            (|m| m.pitch_deg = 200.0, "pitch_deg"),
            (|m| m.roll_deg = f32::INFINITY, "roll_deg"),
        ];
        Mount::default().validate().unwrap();
        for (f, key) in mounts {
            let mut m = Mount::default();
            f(&mut m);
            assert_eq!(m.validate().unwrap_err().key, key);
        }
    }

    #[test]
    fn the_mount_is_the_extrinsics_in_degrees() {
        let m = Mount { x_m: 0.2, y_m: -0.05, z_m: 0.4, roll_deg: 2.0, pitch_deg: 25.0, yaw_deg: -5.0 };
        let e = m.extrinsics();
        assert_eq!((e.x_m, e.y_m, e.height_m), (0.2, -0.05, 0.4));
        assert!((e.pitch_rad - 25f32.to_radians()).abs() < 1e-6 && (e.roll_rad - 2f32.to_radians()).abs() < 1e-6 && (e.yaw_rad + 5f32.to_radians()).abs() < 1e-6);
        assert_eq!(Mount::default().pitch_deg, 10.0);
        assert_eq!(Mount::from(e), m);
    }
}
