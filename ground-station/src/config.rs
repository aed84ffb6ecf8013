//! `station.toml`, read once into one checked type: `[link]` (the QUIC server,
//! [`ServerConfig`]) and `[processor]` (detection and planning,
//! [`DetectAndPlanConfig`]). Every value is checked by pure `validate()`s;
//! [`StationConfig::load`] adds the file I/O (the pairing files) and returns a
//! [`CheckedStationConfig`]. Errors name the file, the key and the problem.

use std::path::Path;

use protocol::config::ConfigError;
use protocol::session::quic::Identity;
use serde::Deserialize;

use crate::dashboard::DashboardConfig;
use crate::detect_and_plan::DetectAndPlanConfig;
use crate::foxglove_bridge::FoxgloveConfig;
use crate::link::ServerConfig;

/// The whole `station.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationConfig {
    pub link: ServerConfig,
    #[serde(default)]
    pub processor: DetectAndPlanConfig,
    #[serde(default)]
    pub dashboard: DashboardConfig,
    #[serde(default)]
    pub foxglove: FoxgloveConfig,
}

impl StationConfig {
    /// Parses `station.toml` text; relative TLS paths are taken relative to `path`.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut c: StationConfig = link_io::config_file::parse_toml(text).map_err(|e| e.in_file(path.display()))?;
        link_io::config_file::resolve_tls_paths(&mut c.link.tls, path);
        c.dashboard.resolve_paths(path);
        Ok(c)
    }

    /// Reads `path` once and checks everything, the pairing files included.
    pub fn load(path: &Path) -> Result<CheckedStationConfig, ConfigError> {
        Self::parse(&link_io::config_file::read_text(path)?, path)?.check().map_err(|e| e.in_file(path.display()))
    }

    /// Every value (pure: no files read).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.link.validate().map_err(|e| e.within("link"))?;
        self.processor.validate().map_err(|e| e.within("processor"))?;
        self.dashboard.validate().map_err(|e| e.within("dashboard"))?;
        self.foxglove.validate().map_err(|e| e.within("foxglove"))
    }

    /// [`validate`](Self::validate), then loads the pairing identity and checks it.
    pub fn check(self) -> Result<CheckedStationConfig, ConfigError> {
        self.validate()?;
        let (identity, warnings) = self.link.load_identity().map_err(|e| e.within("link"))?;
        let dashboard_token = if self.dashboard.enabled { self.dashboard.load_token().map_err(|e| e.within("dashboard"))? } else { None };
        Ok(CheckedStationConfig { config: self, identity, warnings, dashboard_token })
    }
}

/// A station config every check has passed, with its pairing identity loaded.
#[derive(Debug)]
pub struct CheckedStationConfig {
    config: StationConfig,
    identity: Identity,
    warnings: Vec<String>,
    dashboard_token: Option<String>,
}

impl CheckedStationConfig {
    pub fn config(&self) -> &StationConfig {
        &self.config
    }
    /// Valid but unsafe values and certificates close to expiry, each naming its key.
    pub fn warnings(&self) -> Vec<String> {
        let mut w: Vec<String> = self.config.link.warnings().into_iter().map(|s| format!("link.{s}")).collect();
        w.extend(self.warnings.iter().map(|s| format!("link.tls: {s}")));
        w
    }
    /// The config with the dashboard moved to `listen` (and checked again).
    pub fn with_dashboard_listen(mut self, listen: std::net::SocketAddr) -> Result<Self, ConfigError> {
        self.config.dashboard.listen = listen;
        self.config.dashboard.enabled = true;
        self.config.dashboard.validate().map_err(|e| e.within("dashboard"))?;
        if self.dashboard_token.is_none() {
            self.dashboard_token = self.config.dashboard.load_token().map_err(|e| e.within("dashboard"))?;
        }
        Ok(self)
    }

    /// The dashboard's access token (read from `dashboard.token_file`).
    pub fn dashboard_token(&self) -> Option<&str> {
        self.dashboard_token.as_deref()
    }
    pub fn into_parts(self) -> (StationConfig, Identity) {
        (self.config, self.identity)
    }
}
