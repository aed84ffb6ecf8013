//! `rover.toml`, read once into one checked type: `[link]` (the QUIC client,
//! [`AgentConfig`]), `[drive]` (the motor backend), `[camera]` (the frame
//! source) and `[sim]` (the simulator, with the `sim` feature). Every value is
//! checked by pure `validate()`s; [`RoverConfig::load`] adds the file I/O (the
//! pairing files) and returns a [`CheckedRoverConfig`], the only form the run
//! takes. Errors name the file, the key and the problem.

use std::path::{Path, PathBuf};

use protocol::config::ConfigError;
use protocol::session::quic::Identity;
use serde::Deserialize;

use crate::drive::DriveConfig;
use crate::link::AgentConfig;
use crate::source::realsense_params::{Mount, RealsenseParams};
use crate::source::Pacing;

/// The whole `rover.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoverConfig {
    pub link: AgentConfig,
    /// The motor backend; `--drive` overrides it (log to stdout when neither says).
    #[serde(default)]
    pub drive: Option<DriveConfig>,
    /// The frame source; `--camera` overrides it.
    #[serde(default)]
    pub camera: CameraConfig,
    /// The simulator for `camera.source = "sim"`.
    #[cfg(feature = "sim")]
    #[serde(default)]
    pub sim: Option<rover_sim::SimConfig>,
    /// Kept only to say that this build cannot use it.
    #[cfg(not(feature = "sim"))]
    #[serde(default)]
    pub sim: Option<toml::Value>,
}

/// Which frame source feeds the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraSource {
    /// The D435 (or a librealsense `.bag` as `file`), with the `realsense` feature.
    #[default]
    Realsense,
    /// A capture from `rover-agent record` (`file`).
    Replay,
    /// The simulator's virtual D435 (`world`), with the `sim` feature.
    Sim,
    /// A D435-like test pattern, 848×480 @ 30 fps.
    Synthetic,
}

impl CameraSource {
    pub fn name(self) -> &'static str {
        match self {
            CameraSource::Realsense => "realsense",
            CameraSource::Replay => "replay",
            CameraSource::Sim => "sim",
            CameraSource::Synthetic => "synthetic",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        [CameraSource::Realsense, CameraSource::Replay, CameraSource::Sim, CameraSource::Synthetic].into_iter().find(|c| c.name() == s)
    }
}

/// The `[camera]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub source: CameraSource,
    /// The capture to replay, or a `.bag` for `realsense`; relative to rover.toml.
    pub file: Option<PathBuf>,
    /// How a replayed file is paced.
    pub pacing: Pacing,
    /// The world for `sim`: a bundled name or a world TOML file.
    pub world: String,
    /// The D435's stream mode, sensor options and post-processing (`source = "realsense"`).
    pub realsense: RealsenseParams,
    /// Where the camera sits on the rover (the live camera's; recordings and
    /// the simulator carry their own).
    pub mount: Mount,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            source: CameraSource::Realsense,
            file: None,
            pacing: Pacing::RealTime,
            world: "indoor_three".into(),
            realsense: RealsenseParams::default(),
            mount: Mount::default(),
        }
    }
}

impl CameraConfig {
    /// Checks the table on its own (a replay needs its file).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.realsense.validate().map_err(|e| e.within("realsense"))?;
        self.mount.validate().map_err(|e| e.within("mount"))?;
        match self.source {
            CameraSource::Replay if self.file.is_none() => Err(ConfigError::new("file", "source \"replay\" needs a file")),
            _ => Ok(()),
        }
    }

    /// The realsense source's parameters: `[camera.realsense]`, the mount, and
    /// `file` / `pacing` for a librealsense recording.
    pub fn realsense_params(&self) -> RealsenseParams {
        RealsenseParams {
            playback_file: self.file.clone(),
            real_time: self.pacing == Pacing::RealTime,
            extrinsics: self.mount.extrinsics(),
            ..self.realsense.clone()
        }
    }

    /// [`validate`](Self::validate), and that this build has the source. The
    /// runner checks the camera it will open (the config's, or `--camera`'s).
    pub fn validate_for_this_build(&self) -> Result<(), ConfigError> {
        self.validate()?;
        match self.source {
            CameraSource::Realsense if !cfg!(feature = "realsense") => {
                Err(ConfigError::new("source", "\"realsense\": this build has no RealSense support (build with --features realsense)"))
            }
            CameraSource::Sim if !cfg!(feature = "sim") => {
                Err(ConfigError::new("source", "\"sim\": this build has no simulator (build with --features sim)"))
            }
            _ => Ok(()),
        }
    }
}

impl RoverConfig {
    /// Parses `rover.toml` text; relative paths are taken relative to `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut c: RoverConfig = link_io::config_file::parse_toml(text).map_err(|e| e.in_file(path.display()))?;
        c.resolve_paths(path);
        Ok(c)
    }

    /// Reads `path` once and checks everything, the pairing files included.
    pub fn load(path: &Path) -> Result<CheckedRoverConfig, ConfigError> {
        Self::parse(&link_io::config_file::read_text(path)?, path)?.check().map_err(|e| e.in_file(path.display()))
    }

    fn resolve_paths(&mut self, path: &Path) {
        link_io::config_file::resolve_tls_paths(&mut self.link.tls, path);
        let base = path.parent().unwrap_or(Path::new("."));
        if let Some(f) = self.camera.file.as_mut().filter(|f| f.is_relative()) {
            *f = base.join(&*f);
        }
    }

    /// Every value (pure: no files read).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.link.validate().map_err(|e| e.within("link"))?;
        if let Some(d) = &self.drive {
            d.validate().map_err(|e| ConfigError::new("", e.to_string()).within("drive"))?;
        }
        self.camera.validate().map_err(|e| e.within("camera"))?;
        #[cfg(feature = "sim")]
        if let Some(s) = &self.sim {
            s.validate().map_err(|e| match e {
                rover_sim::SimError::Config(c) => c.within("sim"),
                other => ConfigError::new("sim", other.to_string()),
            })?;
        }
        #[cfg(not(feature = "sim"))]
        if self.sim.is_some() {
            return Err(ConfigError::new("sim", "this build has no simulator (build with --features sim)"));
        }
        Ok(())
    }

    /// [`validate`](Self::validate), then loads the pairing identity and checks
    /// it can work for this rover now.
    pub fn check(self) -> Result<CheckedRoverConfig, ConfigError> {
        self.validate()?;
        let (identity, warnings) = self.link.load_identity().map_err(|e| e.within("link"))?;
        Ok(CheckedRoverConfig { config: self, identity, warnings })
    }
}

/// A rover config every check has passed, with its pairing identity loaded.
#[derive(Debug)]
pub struct CheckedRoverConfig {
    config: RoverConfig,
    identity: Identity,
    warnings: Vec<String>,
}

impl CheckedRoverConfig {
    pub fn config(&self) -> &RoverConfig {
        &self.config
    }
    /// Valid but unsafe values and certificates close to expiry, each naming its key.
    pub fn warnings(&self) -> Vec<String> {
        let mut w: Vec<String> = self.config.link.warnings().into_iter().map(|s| format!("link.{s}")).collect();
        w.extend(self.warnings.iter().map(|s| format!("link.tls: {s}")));
        w
    }
    pub fn into_parts(self) -> (RoverConfig, Identity) {
        (self.config, self.identity)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINK: &str = "[link]\nrover_id = \"rover-1\"\nstation = \"127.0.0.1:4433\"\n[link.tls]\nca_cert = \"ca.pem\"\ncert = \"rover.pem\"\nkey = \"rover.key\"\n";

    fn error(extra: &str) -> String {
        let path = Path::new("/etc/rover/rover.toml");
        match RoverConfig::parse(&format!("{LINK}{extra}"), path) {
            Err(e) => e.to_string(),
            Ok(c) => c.validate().map_err(|e| e.in_file(path.display())).unwrap_err().to_string(),
        }
    }

    #[test]
    fn every_error_names_the_file_the_key_and_the_problem() {
        assert_eq!(error("[link.session]\ncommand_timeout_ms = 0\n"), "/etc/rover/rover.toml: link.session.command_timeout_ms: must be in 20..=5000 (got 0)");
        assert_eq!(error("[link.fec]\nloss_floor = 0.9\n"), "/etc/rover/rover.toml: link.fec.loss_floor: must be in 0..0.5 (got 0.9)");
        assert_eq!(error("[camera]\nsource = \"replay\"\n"), "/etc/rover/rover.toml: camera.file: source \"replay\" needs a file");
        let e = error("[camera]\nsourc = \"sim\"\n");
        assert!(e.starts_with("/etc/rover/rover.toml: camera.sourc: unknown field"), "{e}");
        let e = error("[link.session]\ncommand_timeout_ms = \"fast\"\n");
        assert!(e.starts_with("/etc/rover/rover.toml: link.session.command_timeout_ms: ") && e.contains("line 9"), "{e}");
        assert_eq!(error("[camera.mount]\npitch_deg = 200.0\n"), "/etc/rover/rover.toml: camera.mount.pitch_deg: 200° is outside ±180°");
        assert!(error("[camera.realsense]\nfps = 31\n").starts_with("/etc/rover/rover.toml: camera.realsense.fps: 31 is not a D435 depth rate"));
        let e = error("[camera.realsense.post]\nsharpen = true\n");
        assert!(e.starts_with("/etc/rover/rover.toml: camera.realsense.post.sharpen: unknown field"), "{e}");
        #[cfg(feature = "sim")]
        assert_eq!(error("[sim.rover]\nlength_m = -1.0\n"), "/etc/rover/rover.toml: sim.rover.length_m: must be > 0 (got -1)");
    }

    #[test]
    fn paths_are_relative_to_the_file_and_the_defaults_are_valid() {
        let c = RoverConfig::parse(&format!("{LINK}[camera]\nsource = \"replay\"\nfile = \"cap.rvr\"\n"), Path::new("/etc/rover/rover.toml")).unwrap();
        c.validate().unwrap();
        assert_eq!(c.link.tls.ca_cert, Path::new("/etc/rover/ca.pem"));
        assert_eq!(c.camera.file.as_deref(), Some(Path::new("/etc/rover/cap.rvr")));
        assert_eq!(CameraSource::from_name("synthetic"), Some(CameraSource::Synthetic));
        assert_eq!(CameraSource::from_name("webcam"), None);
    }

    #[test]
    fn the_camera_table_and_mount_become_the_realsense_parameters() {
        let text = format!(
            "{LINK}[camera]\nfile = \"walk.bag\"\npacing = \"as-fast-as-possible\"\n[camera.realsense]\nwidth = 424\nheight = 240\nfps = 15\nemitter = true\nlaser_power_mw = 150.0\n[camera.realsense.post]\nspatial = true\n[camera.mount]\nz_m = 0.42\npitch_deg = 22.5\nroll_deg = -1.5\n"
        );
        let c = RoverConfig::parse(&text, Path::new("/etc/rover/rover.toml")).unwrap();
        c.validate().unwrap();
        let p = c.camera.realsense_params();
        assert_eq!((p.width, p.height, p.fps, p.emitter, p.laser_power_mw, p.post.spatial), (424, 240, 15, Some(true), Some(150.0), true));
        assert_eq!(p.playback_file.as_deref(), Some(Path::new("/etc/rover/walk.bag")));
        assert!(!p.real_time);
        assert_eq!(p.extrinsics.height_m, 0.42);
        assert!((p.extrinsics.pitch_rad - 22.5f32.to_radians()).abs() < 1e-6 && (p.extrinsics.roll_rad + 1.5f32.to_radians()).abs() < 1e-6);
        // Unset mount keys keep the default mount's.
        assert_eq!(p.extrinsics.x_m, protocol::camera::Extrinsics::default().x_m);
    }
}
