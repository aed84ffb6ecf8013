//! The `[dashboard]` table of `station.toml`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use protocol::config::ConfigError;
use serde::Deserialize;

/// Where and how the dashboard is served.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DashboardConfig {
    /// Serve the dashboard at all.
    pub enabled: bool,
    /// TCP address (HTTP). Off loopback, `token_file` is required.
    pub listen: SocketAddr,
    /// File holding the access token (one line; relative paths are relative
    /// to the config file). Needed to bind anything but loopback.
    pub token_file: Option<PathBuf>,
    /// Websocket updates per second.
    pub update_hz: f64,
}

impl Default for DashboardConfig {
    fn default() -> Self {
        DashboardConfig { enabled: true, listen: SocketAddr::from(([127, 0, 0, 1], 8433)), token_file: None, update_hz: 10.0 }
    }
}

/// Shortest token accepted (characters): guessing must not be practical.
pub const MIN_TOKEN_CHARS: usize = 16;

impl DashboardConfig {
    /// Checks every value; keys are relative to the `dashboard` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.update_hz.is_finite() && (1.0..=60.0).contains(&self.update_hz)) {
            return Err(ConfigError::new("update_hz", format!("must be in 1..=60, got {}", self.update_hz)));
        }
        if self.enabled && !self.listen.ip().is_loopback() && self.token_file.is_none() {
            return Err(ConfigError::new(
                "listen",
                format!("{} is not loopback: anyone on that network could stop or drive the rover; set token_file (or listen on 127.0.0.1)", self.listen),
            ));
        }
        Ok(())
    }

    /// Takes a relative `token_file` relative to the config file at `config_path`.
    pub fn resolve_paths(&mut self, config_path: &Path) {
        if let Some(t) = &mut self.token_file {
            if t.is_relative() {
                if let Some(dir) = config_path.parent() {
                    *t = dir.join(&*t);
                }
            }
        }
    }

    /// Reads the token, if one is configured.
    pub fn load_token(&self) -> Result<Option<String>, ConfigError> {
        let Some(path) = &self.token_file else { return Ok(None) };
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::new("token_file", format!("{}: {e}", path.display())))?;
        let token = text.trim().to_string();
        if token.chars().count() < MIN_TOKEN_CHARS || token.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err(ConfigError::new(
                "token_file",
                format!("{}: the token must be one word of at least {MIN_TOKEN_CHARS} printable characters", path.display()),
            ));
        }
        Ok(Some(token))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_loopback_needs_a_token_and_the_token_must_be_long() {
        let mut c = DashboardConfig::default();
        c.validate().unwrap();
        c.listen = "0.0.0.0:8080".parse().unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("listen") && e.contains("token_file"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("short"), "abc\n").unwrap();
        std::fs::write(dir.path().join("good"), "0123456789abcdefXYZ\n").unwrap();
        c.token_file = Some("short".into());
        c.validate().unwrap();
        c.resolve_paths(&dir.path().join("station.toml"));
        let e = c.load_token().unwrap_err().to_string();
        assert!(e.contains("token_file") && e.contains("at least"), "{e}");
        c.token_file = Some(dir.path().join("good"));
        assert_eq!(c.load_token().unwrap().as_deref(), Some("0123456789abcdefXYZ"));
        c.token_file = Some(dir.path().join("missing"));
        assert!(c.load_token().unwrap_err().to_string().contains("missing"));
        c.update_hz = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("update_hz"));
    }
}
