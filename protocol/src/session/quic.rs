//! QUIC/TLS configuration shared by both ends (feature `quic`): transport
//! tuning for a rover link, mutual-TLS configs from the pairing PEM files, and
//! the monotonic clock the sessions are driven by.
//!
//! This builds configuration values only; the sockets live in
//! `ground_station::link` and `rover_agent::link`. It is here so both ends use
//! one copy of the ALPN, the PEM loading and the transport settings.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use serde::{Deserialize, Serialize};

/// ALPN protocol id of the rover link; a peer speaking anything else fails the handshake.
pub const ALPN: &[u8] = b"rover-link/1";

/// Errors building QUIC/TLS configuration.
#[derive(Debug, thiserror::Error)]
pub enum QuicConfigError {
    #[error("{path}: {detail}")]
    File { path: String, detail: String },
    #[error("tls: {0}")]
    Tls(String),
    #[error("invalid transport config: {0}")]
    Invalid(String),
}

/// QUIC congestion controller (quinn::congestion).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Congestion {
    /// Loss-based, the Internet default; backs off hard on Wi-Fi loss.
    Cubic,
    /// Classic Reno; the most conservative.
    NewReno,
    /// Model-based: keeps throughput under random (non-congestion) loss, good for Wi-Fi.
    #[default]
    Bbr,
}

/// Transport settings. quinn's defaults (30 s idle timeout, no keep-alive) are
/// wrong for a rover: a dead link must be noticed within a couple of seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportParams {
    /// Close the connection after this long without any packet from the peer (ms).
    pub idle_timeout_ms: u64,
    /// Send a keep-alive when idle this long (ms); must be well below the idle timeout.
    pub keep_alive_ms: u64,
    pub congestion: Congestion,
    /// Frame streams the station lets a rover have open at once.
    pub max_frame_streams: u32,
    /// Per-stream receive window (KiB); must hold one whole frame.
    pub stream_window_kib: u64,
    /// Send buffer (KiB). Small on purpose: a big buffer hides a slow link
    /// (frames queue in it) instead of letting the rover degrade.
    pub send_window_kib: u64,
    /// Initial RTT estimate (ms) before the first measurement.
    pub initial_rtt_ms: u64,
    /// Accept QUIC datagrams (commands, pings). Off makes the peer fall back to
    /// the control stream, e.g. through middleboxes that break datagrams.
    pub datagrams: bool,
}

impl Default for TransportParams {
    fn default() -> Self {
        TransportParams {
            idle_timeout_ms: 2000,
            keep_alive_ms: 250,
            congestion: Congestion::Bbr,
            max_frame_streams: 4,
            stream_window_kib: 8 * 1024,
            send_window_kib: 1024,
            initial_rtt_ms: 20,
            datagrams: true,
        }
    }
}

impl TransportParams {
    pub fn validate(&self) -> Result<(), QuicConfigError> {
        let bad = |m: String| Err(QuicConfigError::Invalid(m));
        if !(100..=60_000).contains(&self.idle_timeout_ms) {
            return bad(format!("idle_timeout_ms = {} must be in 100..=60000", self.idle_timeout_ms));
        }
        if self.keep_alive_ms == 0 || self.keep_alive_ms * 2 > self.idle_timeout_ms {
            return bad(format!("keep_alive_ms = {} must be > 0 and at most half of idle_timeout_ms", self.keep_alive_ms));
        }
        if !(1..=64).contains(&self.max_frame_streams) {
            return bad("max_frame_streams must be in 1..=64".into());
        }
        if !(64..=262_144).contains(&self.stream_window_kib) || !(64..=262_144).contains(&self.send_window_kib) {
            return bad("stream_window_kib and send_window_kib must be in 64..=262144".into());
        }
        if !(1..=5000).contains(&self.initial_rtt_ms) {
            return bad("initial_rtt_ms must be in 1..=5000".into());
        }
        Ok(())
    }

    /// The quinn transport config these settings describe.
    pub fn to_quinn(&self) -> Result<quinn::TransportConfig, QuicConfigError> {
        self.validate()?;
        let mut t = quinn::TransportConfig::default();
        let idle = quinn::IdleTimeout::try_from(Duration::from_millis(self.idle_timeout_ms))
            .map_err(|e| QuicConfigError::Invalid(format!("idle_timeout_ms: {e}")))?;
        t.max_idle_timeout(Some(idle));
        t.keep_alive_interval(Some(Duration::from_millis(self.keep_alive_ms)));
        t.max_concurrent_uni_streams(self.max_frame_streams.into());
        // One control stream per connection.
        t.max_concurrent_bidi_streams(1u32.into());
        let window = quinn::VarInt::from_u64(self.stream_window_kib * 1024).expect("validated range");
        t.stream_receive_window(window);
        t.receive_window(quinn::VarInt::from_u64(self.stream_window_kib * 1024 * 2).expect("validated range"));
        t.send_window(self.send_window_kib * 1024);
        t.initial_rtt(Duration::from_millis(self.initial_rtt_ms));
        t.datagram_receive_buffer_size(self.datagrams.then_some(256 * 1024));
        t.datagram_send_buffer_size(64 * 1024);
        match self.congestion {
            Congestion::Cubic => t.congestion_controller_factory(Arc::new(quinn::congestion::CubicConfig::default())),
            Congestion::NewReno => t.congestion_controller_factory(Arc::new(quinn::congestion::NewRenoConfig::default())),
            Congestion::Bbr => t.congestion_controller_factory(Arc::new(quinn::congestion::BbrConfig::default())),
        };
        Ok(t)
    }
}

/// PEM files of one end's identity, as `ground-station pair` writes them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    /// The station CA certificate: the only issuer this end trusts.
    pub ca_cert: PathBuf,
    /// This end's certificate (issued by the CA).
    pub cert: PathBuf,
    /// This end's private key.
    pub key: PathBuf,
}

impl TlsFiles {
    /// Checks the files exist and parse.
    pub fn validate(&self) -> Result<(), QuicConfigError> {
        load_identity(self).map(|_| ())
    }
}

fn read(path: &Path) -> Result<Vec<u8>, QuicConfigError> {
    std::fs::read(path).map_err(|e| QuicConfigError::File { path: path.display().to_string(), detail: e.to_string() })
}

fn file_err(path: &Path, detail: impl ToString) -> QuicConfigError {
    QuicConfigError::File { path: path.display().to_string(), detail: detail.to_string() }
}

/// This end's certificate chain and key, and the CA as the only trust root.
pub struct Identity {
    pub chain: Vec<CertificateDer<'static>>,
    pub key: PrivateKeyDer<'static>,
    pub roots: rustls::RootCertStore,
}

/// Loads and parses the PEM files.
pub fn load_identity(files: &TlsFiles) -> Result<Identity, QuicConfigError> {
    let certs = |path: &Path| -> Result<Vec<CertificateDer<'static>>, QuicConfigError> {
        let bytes = read(path)?;
        let v: Vec<_> = CertificateDer::pem_slice_iter(&bytes)
            .collect::<Result<_, _>>()
            .map_err(|e| file_err(path, format!("not a PEM certificate: {e}")))?;
        if v.is_empty() {
            return Err(file_err(path, "contains no certificate"));
        }
        Ok(v)
    };
    let chain = certs(&files.cert)?;
    let ca = certs(&files.ca_cert)?;
    let key_bytes = read(&files.key)?;
    let key = PrivateKeyDer::from_pem_slice(&key_bytes).map_err(|e| file_err(&files.key, format!("not a PEM private key: {e}")))?;
    let mut roots = rustls::RootCertStore::empty();
    for c in ca {
        roots.add(c).map_err(|e| file_err(&files.ca_cert, format!("unusable CA certificate: {e}")))?;
    }
    Ok(Identity { chain, key, roots })
}

// The workspace builds rustls with ring only (no aws-lc toolchain on the rover);
// rustls deprecates ring's provider solely for lacking post-quantum key exchange.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Server (station) config: presents its CA-issued certificate, and demands a
/// client certificate issued by the same CA (any other peer fails the handshake).
pub fn server_config(files: &TlsFiles, transport: &TransportParams) -> Result<quinn::ServerConfig, QuicConfigError> {
    let id = load_identity(files)?;
    let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(Arc::new(id.roots), provider())
        .build()
        .map_err(|e| QuicConfigError::Tls(format!("client verifier: {e}")))?;
    let mut tls = rustls::ServerConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| QuicConfigError::Tls(e.to_string()))?
        .with_client_cert_verifier(verifier)
        .with_single_cert(id.chain, id.key)
        .map_err(|e| QuicConfigError::Tls(format!("station certificate/key: {e}")))?;
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let q = quinn::crypto::rustls::QuicServerConfig::try_from(tls).map_err(|e| QuicConfigError::Tls(e.to_string()))?;
    let mut cfg = quinn::ServerConfig::with_crypto(Arc::new(q));
    cfg.transport_config(Arc::new(transport.to_quinn()?));
    Ok(cfg)
}

/// Client (rover) config: verifies the station against the CA only, and
/// authenticates with the rover's CA-issued certificate.
pub fn client_config(files: &TlsFiles, transport: &TransportParams) -> Result<quinn::ClientConfig, QuicConfigError> {
    let id = load_identity(files)?;
    let mut tls = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| QuicConfigError::Tls(e.to_string()))?
        .with_root_certificates(id.roots)
        .with_client_auth_cert(id.chain, id.key)
        .map_err(|e| QuicConfigError::Tls(format!("rover certificate/key: {e}")))?;
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let q = quinn::crypto::rustls::QuicClientConfig::try_from(tls).map_err(|e| QuicConfigError::Tls(e.to_string()))?;
    let mut cfg = quinn::ClientConfig::new(Arc::new(q));
    cfg.transport_config(Arc::new(transport.to_quinn()?));
    Ok(cfg)
}

/// A monotonic microsecond clock from an arbitrary origin: the `now_us` the
/// sessions are driven by. Each process has its own; Ping/Pong relates them.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MonotonicClock {
    pub fn new() -> Self {
        // Start at 1 s so that "time zero" never coincides with a real event.
        MonotonicClock { origin: Instant::now() - Duration::from_secs(1) }
    }
    pub fn now_us(&self) -> u64 {
        self.origin.elapsed().as_micros() as u64
    }
    /// The Instant of a clock reading (for timers).
    pub fn instant_at(&self, us: u64) -> Instant {
        self.origin + Duration::from_micros(us)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transport_defaults_are_valid_and_bad_values_named() {
        TransportParams::default().to_quinn().unwrap();
        let mut t = TransportParams::default();
        t.keep_alive_ms = 5000;
        assert!(matches!(t.validate(), Err(QuicConfigError::Invalid(m)) if m.contains("keep_alive_ms")));
    }

    #[test]
    fn missing_files_are_named() {
        let f = TlsFiles { ca_cert: "/nonexistent/ca.pem".into(), cert: "/nonexistent/c.pem".into(), key: "/nonexistent/k.pem".into() };
        let e = load_identity(&f).err().unwrap().to_string();
        assert!(e.contains("/nonexistent/c.pem"), "{e}");
    }
}
