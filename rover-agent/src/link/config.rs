//! The agent's link configuration: the `[link]` table of `rover.toml`.

use std::net::SocketAddr;

use protocol::config::ConfigError;
use protocol::frame_fec::FecParams;
use protocol::messages::CodecId;
use protocol::session::pki::Role;
use protocol::session::quic::{Identity, TlsFiles, TransportParams};
use protocol::session::RoverSessionConfig;
use serde::{Deserialize, Serialize};

/// Link configuration of the agent (the `[link]` table of `rover.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// This rover's id; must match the name in its certificate.
    pub rover_id: String,
    /// The station's UDP address.
    #[serde(default = "default_station")]
    pub station: SocketAddr,
    /// The name in the station's certificate (checked against the CA).
    #[serde(default = "default_server_name")]
    pub server_name: String,
    /// This rover's certificate and key, and the station CA (from `ground-station pair`).
    pub tls: TlsFiles,
    /// Codecs offered to the station, preferred first.
    #[serde(default = "default_codecs")]
    pub codecs: Vec<CodecId>,
    /// Re-apply the current twist to the drive at least this often (ms), so a
    /// motor controller with its own timeout keeps moving.
    #[serde(default = "default_drive_interval")]
    pub drive_interval_ms: u64,
    /// How frames travel: `datagrams` (erasure-coded, default) or `stream`.
    #[serde(default)]
    pub frame_transport: FrameTransport,
    /// Redundancy of datagram frames, sized from the measured loss rate.
    #[serde(default)]
    pub fec: FecParams,
    #[serde(default)]
    pub transport: TransportParams,
    #[serde(default)]
    pub session: RoverSessionConfig,
}

pub use protocol::session::FrameTransport;

fn default_station() -> SocketAddr {
    "127.0.0.1:4433".parse().expect("literal")
}
fn default_server_name() -> String {
    "station".into()
}
fn default_codecs() -> Vec<CodecId> {
    vec![CodecId::DepthLossless, CodecId::DepthSensorPrecision, CodecId::Raw16]
}
fn default_drive_interval() -> u64 {
    50
}

impl AgentConfig {
    /// Defaults for everything but identity and files.
    pub fn new(rover_id: &str, station: SocketAddr, tls: TlsFiles) -> Self {
        AgentConfig {
            rover_id: rover_id.into(),
            station,
            server_name: default_server_name(),
            tls,
            codecs: default_codecs(),
            drive_interval_ms: default_drive_interval(),
            frame_transport: FrameTransport::default(),
            fec: FecParams::default(),
            transport: TransportParams::default(),
            session: RoverSessionConfig::default(),
        }
    }

    /// Checks every value (pure: the pairing files are read by
    /// [`load_identity`](Self::load_identity)); keys are relative to `[link]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Err(e) = protocol::messages::check_name(&self.rover_id) {
            return Err(ConfigError::new("rover_id", format!("{:?}: {e}", self.rover_id)));
        }
        if rustls::pki_types::ServerName::try_from(self.server_name.as_str()).is_err() {
            return Err(ConfigError::new("server_name", format!("{:?} is not a DNS name", self.server_name)));
        }
        if self.codecs.is_empty() {
            return Err(ConfigError::new("codecs", "must not be empty"));
        }
        if self.codecs.contains(&CodecId::QuantizedPoints) {
            return Err(ConfigError::new("codecs", "quantized-points is for unorganized clouds, not depth frames"));
        }
        protocol::config::in_range("drive_interval_ms", self.drive_interval_ms, 5, 100)?;
        if self.station.port() == 0 || self.station.ip().is_unspecified() {
            return Err(ConfigError::new("station", format!("\"{}\": not an address a station can listen on (port 0 or an unspecified IP)", self.station)));
        }
        self.fec.validate().map_err(|e| e.within("fec"))?;
        self.transport.validate().map_err(|e| e.within("transport"))?;
        self.session.validate().map_err(|e| e.within("session"))?;
        Ok(())
    }

    /// Reads the pairing files and checks them for this rover (chain, role,
    /// name, expiry, key); returns the identity and its warnings.
    pub fn load_identity(&self) -> Result<(Identity, Vec<String>), ConfigError> {
        link_io::pem::load_checked_identity(&self.tls, Role::Rover { rover_id: &self.rover_id }).map_err(|e| ConfigError::new("tls", e.to_string()))
    }

    /// Valid but unsafe values, in words, each naming its key (within `[link]`).
    pub fn warnings(&self) -> Vec<String> {
        self.session.warnings().into_iter().map(|s| format!("session.{s}")).collect()
    }
}

