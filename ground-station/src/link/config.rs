//! The station's link configuration: the `[link]` table of `station.toml`.

use std::net::SocketAddr;

use link_io::pem::load_checked_identity;
use protocol::config::{in_range, ConfigError};
use protocol::session::pki::Role;
use protocol::session::quic::{Identity, TlsFiles, TransportParams};
use protocol::session::StationSessionConfig;
use serde::{Deserialize, Serialize};

/// Station link configuration (the `[link]` part of `station.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// UDP address to listen on.
    #[serde(default = "default_listen")]
    pub listen: SocketAddr,
    /// Name shown to rovers in the HelloReply.
    #[serde(default = "default_station_id")]
    pub station_id: String,
    /// The station's certificate, key and CA (from `ground-station pair`).
    pub tls: TlsFiles,
    /// Most rovers served at once; further connections are refused.
    #[serde(default = "default_max_rovers")]
    pub max_rovers: usize,
    /// How long a rover may take to open its control stream and send Hello (ms).
    #[serde(default = "default_handshake_ms")]
    pub handshake_timeout_ms: u64,
    /// Unfinished handshakes (TLS and Hello not yet done) beyond this many make
    /// a new connection prove its address with a QUIC Retry first: a flood of
    /// half-open handshakes then holds no state, and a paired rover (whose
    /// QUIC stack answers the Retry) still gets in.
    #[serde(default = "default_retry_above")]
    pub handshake_retry_above: usize,
    /// Most unfinished handshakes at once; further ones are refused. Rovers
    /// count against `max_rovers` only once their Hello is accepted.
    #[serde(default = "default_max_handshakes")]
    pub max_handshakes: usize,
    #[serde(default)]
    pub transport: TransportParams,
    #[serde(default)]
    pub session: StationSessionConfig,
}

fn default_listen() -> SocketAddr {
    "0.0.0.0:4433".parse().expect("literal")
}
fn default_station_id() -> String {
    "station".into()
}
fn default_max_rovers() -> usize {
    16
}
fn default_handshake_ms() -> u64 {
    2000
}
fn default_retry_above() -> usize {
    4
}
fn default_max_handshakes() -> usize {
    64
}

impl ServerConfig {
    /// A config with defaults for everything but the TLS files.
    pub fn new(tls: TlsFiles) -> Self {
        ServerConfig {
            listen: default_listen(),
            station_id: default_station_id(),
            tls,
            max_rovers: default_max_rovers(),
            handshake_timeout_ms: default_handshake_ms(),
            handshake_retry_above: default_retry_above(),
            max_handshakes: default_max_handshakes(),
            transport: TransportParams::default(),
            session: StationSessionConfig::default(),
        }
    }

    /// Checks every value (pure: the pairing files are read by
    /// [`load_identity`](Self::load_identity)); keys are relative to `[link]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        // It travels in every HelloReply (and into rovers' logs): a short printable name.
        if self.station_id.is_empty() || self.station_id.chars().count() > 64 || self.station_id.chars().any(char::is_control) {
            return Err(ConfigError::new(
                "station_id",
                format!("must be 1..=64 printable characters (got {} characters)", self.station_id.chars().count()),
            ));
        }
        in_range("max_rovers", self.max_rovers, 1, 1024)?;
        in_range("handshake_timeout_ms", self.handshake_timeout_ms, 100, 60_000)?;
        in_range("max_handshakes", self.max_handshakes, 1, 4096)?;
        if self.handshake_retry_above > self.max_handshakes {
            return Err(ConfigError::new(
                "handshake_retry_above",
                format!("must be at most max_handshakes = {} (got {})", self.max_handshakes, self.handshake_retry_above),
            ));
        }
        self.transport.validate().map_err(|e| e.within("transport"))?;
        self.session.validate().map_err(|e| e.within("session"))?;
        Ok(())
    }

    /// Reads the pairing files and checks them for the station's role.
    pub fn load_identity(&self) -> Result<(Identity, Vec<String>), ConfigError> {
        load_checked_identity(&self.tls, Role::Station { server_name: None }).map_err(|e| ConfigError::new("tls", e.to_string()))
    }

    /// Valid but unsafe values, in words, each naming its key (within `[link]`).
    pub fn warnings(&self) -> Vec<String> {
        self.session.warnings().into_iter().map(|s| format!("session.{s}")).collect()
    }
}

