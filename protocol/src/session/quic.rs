//! QUIC/TLS configuration shared by both ends (feature `quic`): transport
//! tuning for a rover link and mutual-TLS configs from the pairing PEMs.
//!
//! Sans-IO like the rest of the crate: it builds `quinn-proto` configuration
//! values from bytes; reading the PEM files, the clock and the sockets live at
//! the edges (`rover_agent::link::edge`, `ground_station::link`). `quinn`
//! re-exports these same `quinn-proto` types, so the configs go straight into
//! a `quinn::Endpoint`. It is here so both ends use one copy of the ALPN, the
//! PEM parsing and the transport settings.

use crate::config::{in_range, ConfigError};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use serde::{Deserialize, Serialize};

/// ALPN protocol id of the rover link; a peer speaking anything else fails the handshake.
pub const ALPN: &[u8] = b"rover-link/1";

/// Errors building QUIC/TLS configuration.
#[derive(Debug, thiserror::Error)]
pub enum QuicConfigError {
    /// A PEM input that does not parse (from [`Identity::from_pem`]).
    #[error("{part}: {detail}")]
    Pem { part: PemPart, detail: String },
    /// A PEM file that cannot be read or parsed; the I/O edge that reads
    /// [`TlsFiles`] reports [`QuicConfigError::Pem`] this way, naming the file.
    #[error("{path}: {detail}")]
    File { path: String, detail: String },
    #[error("tls: {0}")]
    Tls(String),
    #[error("invalid transport config: {0}")]
    Invalid(String),
}

/// QUIC congestion controller (quinn_proto::congestion).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Congestion {
    /// Loss-based, the Internet default; backs off on every loss (see `loss_tolerance`).
    Cubic,
    /// Classic Reno; the most conservative.
    NewReno,
    /// Model-based (bandwidth and RTT): bounds the queue it builds (quinn's
    /// BBR, which stalls the first frames; see `delivery_rate`).
    Bbr,
    /// BBR's model without its ProbeRTT stalls: window = 2 × measured delivery
    /// rate × min RTT, floored at the initial window until congestion shows
    /// (`session::delivery_rate`). The default.
    #[default]
    DeliveryRate,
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
    /// Loss ratio (0..=0.5) the congestion controller is not told about: Wi-Fi
    /// loses packets without congestion, and reacting to each loss starves the
    /// link (see `session::loss_tolerant`). 0 gives quinn's stock behaviour.
    pub loss_tolerance: f64,
    /// Frame streams the station lets a rover have open at once.
    pub max_frame_streams: u32,
    /// Per-stream receive window (KiB); must hold one whole frame.
    pub stream_window_kib: u64,
    /// Send buffer (KiB). Small on purpose: a big buffer hides a slow link
    /// (frames queue in it) instead of letting the rover degrade.
    pub send_window_kib: u64,
    /// Outgoing datagram buffer (KiB). Frame shards wait here for the
    /// congestion window. Less than a full-quality frame on purpose: the
    /// agent's send time then shows how fast the link really drains, which is
    /// what the degradation ladder watches (a buffer that swallows whole frames
    /// hides a slow link until frames arrive late).
    pub datagram_send_buffer_kib: u64,
    /// UDP socket receive buffer (KiB). A frame arrives as a burst of ~130
    /// datagrams; the kernel's default (~208 KiB) drops part of it whenever
    /// the receiving task is a few ms late, and a datagram frame cannot wait
    /// for a retransmission. The kernel caps it at `net.core.rmem_max` (a
    /// warning is logged when it does).
    pub udp_buffer_kib: u64,
    /// Initial RTT estimate (ms) before the first measurement.
    pub initial_rtt_ms: u64,
    /// Accept QUIC datagrams (frames, commands, pings). Off makes the peer fall
    /// back to streams (frames on uni streams, the rest on the control stream),
    /// e.g. through middleboxes that break datagrams.
    pub datagrams: bool,
}

impl Default for TransportParams {
    fn default() -> Self {
        TransportParams {
            idle_timeout_ms: 2000,
            keep_alive_ms: 250,
            congestion: Congestion::DeliveryRate,
            loss_tolerance: 0.15,
            max_frame_streams: 4,
            stream_window_kib: 8 * 1024,
            send_window_kib: 1024,
            datagram_send_buffer_kib: 64,
            udp_buffer_kib: 4096,
            initial_rtt_ms: 20,
            datagrams: true,
        }
    }
}

impl TransportParams {
    /// Checks every value; keys are relative to the `transport` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("idle_timeout_ms", self.idle_timeout_ms, 100, 60_000)?;
        if self.keep_alive_ms == 0 || self.keep_alive_ms * 2 > self.idle_timeout_ms {
            return Err(ConfigError::new("keep_alive_ms", format!("must be > 0 and at most half of idle_timeout_ms (got {})", self.keep_alive_ms)));
        }
        if !(self.loss_tolerance.is_finite() && (0.0..=0.5).contains(&self.loss_tolerance)) {
            return Err(ConfigError::new("loss_tolerance", format!("must be in 0..=0.5 (got {})", self.loss_tolerance)));
        }
        in_range("max_frame_streams", self.max_frame_streams, 1, 64)?;
        in_range("stream_window_kib", self.stream_window_kib, 64, 262_144)?;
        in_range("send_window_kib", self.send_window_kib, 64, 262_144)?;
        in_range("datagram_send_buffer_kib", self.datagram_send_buffer_kib, 16, 16_384)?;
        in_range("udp_buffer_kib", self.udp_buffer_kib, 64, 262_144)?;
        in_range("initial_rtt_ms", self.initial_rtt_ms, 1, 5000)?;
        Ok(())
    }

    /// The quinn transport config these settings describe.
    pub fn to_quinn(&self) -> Result<quinn_proto::TransportConfig, QuicConfigError> {
        self.validate().map_err(|e| QuicConfigError::Invalid(e.to_string()))?;
        let mut t = quinn_proto::TransportConfig::default();
        let idle = quinn_proto::IdleTimeout::try_from(Duration::from_millis(self.idle_timeout_ms))
            .map_err(|e| QuicConfigError::Invalid(format!("idle_timeout_ms: {e}")))?;
        t.max_idle_timeout(Some(idle));
        t.keep_alive_interval(Some(Duration::from_millis(self.keep_alive_ms)));
        t.max_concurrent_uni_streams(self.max_frame_streams.into());
        // One control stream per connection.
        t.max_concurrent_bidi_streams(1u32.into());
        let window = quinn_proto::VarInt::from_u64(self.stream_window_kib * 1024).expect("validated range");
        t.stream_receive_window(window);
        t.receive_window(quinn_proto::VarInt::from_u64(self.stream_window_kib * 1024 * 2).expect("validated range"));
        t.send_window(self.send_window_kib * 1024);
        t.initial_rtt(Duration::from_millis(self.initial_rtt_ms));
        t.datagram_receive_buffer_size(self.datagrams.then_some(256 * 1024));
        t.datagram_send_buffer_size(self.datagram_send_buffer_kib as usize * 1024);
        let controller: Arc<dyn quinn_proto::congestion::ControllerFactory + Send + Sync> = match self.congestion {
            Congestion::Cubic => Arc::new(quinn_proto::congestion::CubicConfig::default()),
            Congestion::NewReno => Arc::new(quinn_proto::congestion::NewRenoConfig::default()),
            Congestion::Bbr => Arc::new(quinn_proto::congestion::BbrConfig::default()),
            Congestion::DeliveryRate => Arc::new(super::delivery_rate::DeliveryRateConfig::default()),
        };
        if self.loss_tolerance > 0.0 {
            t.congestion_controller_factory(Arc::new(super::loss_tolerant::LossTolerantConfig {
                inner: controller,
                tolerance: self.loss_tolerance,
            }));
        } else {
            t.congestion_controller_factory(controller);
        }
        Ok(t)
    }
}

/// PEM files of one end's identity, as `ground-station pair` writes them
/// (plain paths: `link_io::pem::read_pem_files` reads them).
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
    /// The file that holds `part`.
    pub fn path_of(&self, part: PemPart) -> &Path {
        match part {
            PemPart::CertChain => &self.cert,
            PemPart::Key => &self.key,
            PemPart::Ca => &self.ca_cert,
        }
    }
}

/// Which PEM input of an [`Identity`] an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PemPart {
    /// This end's certificate chain.
    CertChain,
    /// This end's private key.
    Key,
    /// The CA certificate(s) trusted as roots.
    Ca,
}

impl fmt::Display for PemPart {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PemPart::CertChain => "certificate chain",
            PemPart::Key => "private key",
            PemPart::Ca => "CA certificate",
        })
    }
}

/// This end's certificate chain and key, and the CA as the only trust root.
pub struct Identity {
    pub chain: Vec<CertificateDer<'static>>,
    pub key: PrivateKeyDer<'static>,
    pub roots: rustls::RootCertStore,
    /// The CA certificates `roots` was built from (for [`Identity::check`]).
    pub ca_certs: Vec<CertificateDer<'static>>,
}

impl std::fmt::Debug for Identity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the private key.
        f.debug_struct("Identity").field("chain", &self.chain.len()).field("ca_certs", &self.ca_certs.len()).finish_non_exhaustive()
    }
}

impl Identity {
    /// Parses this end's certificate chain and private key and the CA
    /// certificate(s) from PEM text; errors name the [`PemPart`] at fault.
    pub fn from_pem(cert_chain_pem: &[u8], key_pem: &[u8], ca_pem: &[u8]) -> Result<Identity, QuicConfigError> {
        let err = |part, detail: String| QuicConfigError::Pem { part, detail };
        let certs = |part, pem: &[u8]| -> Result<Vec<CertificateDer<'static>>, QuicConfigError> {
            let v: Vec<_> = CertificateDer::pem_slice_iter(pem)
                .collect::<Result<_, _>>()
                .map_err(|e| err(part, format!("not a PEM certificate: {e}")))?;
            if v.is_empty() {
                return Err(err(part, "contains no certificate".into()));
            }
            Ok(v)
        };
        let chain = certs(PemPart::CertChain, cert_chain_pem)?;
        let ca = certs(PemPart::Ca, ca_pem)?;
        let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(|e| err(PemPart::Key, format!("not a PEM private key: {e}")))?;
        let mut roots = rustls::RootCertStore::empty();
        let ca_list = ca.clone();
        for c in ca {
            roots.add(c).map_err(|e| err(PemPart::Ca, format!("unusable CA certificate: {e}")))?;
        }
        Ok(Identity { chain, key, roots, ca_certs: ca_list })
    }

    /// Checks this identity can work for `role` at `now` (see [`super::pki`]);
    /// returns warnings, such as a certificate close to expiry.
    pub fn check(&self, role: super::pki::Role<'_>, now: rustls::pki_types::UnixTime) -> Result<Vec<String>, QuicConfigError> {
        super::pki::check_identity(&self.chain, &self.key, &self.ca_certs, role, now)
    }
}

// The workspace builds rustls with ring only (no aws-lc toolchain on the rover);
// rustls deprecates ring's provider solely for lacking post-quantum key exchange.
#[allow(deprecated)]
pub(crate) fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Server (station) config: presents its CA-issued certificate, and demands a
/// client certificate issued by the same CA (any other peer fails the handshake).
pub fn server_config(id: Identity, transport: &TransportParams) -> Result<quinn_proto::ServerConfig, QuicConfigError> {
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
    let q = quinn_proto::crypto::rustls::QuicServerConfig::try_from(tls).map_err(|e| QuicConfigError::Tls(e.to_string()))?;
    let mut cfg = quinn_proto::ServerConfig::with_crypto(Arc::new(q));
    cfg.transport_config(Arc::new(transport.to_quinn()?));
    Ok(cfg)
}

/// The station's endpoint config: its stateless-reset key and connection-id
/// key are derived from the station's private key, so they are the same
/// after a restart. A rover still
/// sending on a connection the crashed station had then gets a valid
/// stateless reset from the new process at its first packet, and redials at
/// once instead of waiting out its idle timeout.
pub fn station_endpoint_config(key: &PrivateKeyDer<'_>) -> quinn_proto::EndpointConfig {
    let mut ctx = ring::digest::Context::new(&ring::digest::SHA256);
    ctx.update(b"rover-link stateless reset key v1\0");
    ctx.update(key.secret_der());
    let secret = ctx.finish();
    let mut cfg = quinn_proto::EndpointConfig::new(Arc::new(ring::hmac::Key::new(ring::hmac::HMAC_SHA256, secret.as_ref())));
    // The connection ids must validate after a restart too, or the new process
    // drops the rover's packets as foreign before it would answer with a reset.
    let cid_key = u64::from_le_bytes(secret.as_ref()[..8].try_into().expect("SHA-256 is 32 bytes"));
    cfg.cid_generator(move || Box::new(quinn_proto::HashedConnectionIdGenerator::from_key(cid_key)));
    cfg
}

/// Client (rover) config: verifies the station against the CA only, and
/// authenticates with the rover's CA-issued certificate.
pub fn client_config(id: Identity, transport: &TransportParams) -> Result<quinn_proto::ClientConfig, QuicConfigError> {
    let mut tls = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| QuicConfigError::Tls(e.to_string()))?
        .with_root_certificates(id.roots)
        .with_client_auth_cert(id.chain, id.key)
        .map_err(|e| QuicConfigError::Tls(format!("rover certificate/key: {e}")))?;
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let q = quinn_proto::crypto::rustls::QuicClientConfig::try_from(tls).map_err(|e| QuicConfigError::Tls(e.to_string()))?;
    let mut cfg = quinn_proto::ClientConfig::new(Arc::new(q));
    cfg.transport_config(Arc::new(transport.to_quinn()?));
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transport_defaults_are_valid_and_bad_values_named() {
        TransportParams::default().to_quinn().unwrap();
        let mut t = TransportParams::default();
        t.keep_alive_ms = 5000;
        assert_eq!(t.validate().unwrap_err().key, "keep_alive_ms");
        for bad in [-0.1, 0.6, f64::NAN] {
            let t = TransportParams { loss_tolerance: bad, ..Default::default() };
            assert_eq!(t.validate().unwrap_err().key, "loss_tolerance");
        }
        TransportParams { loss_tolerance: 0.0, congestion: Congestion::Cubic, ..Default::default() }.to_quinn().unwrap();
    }

    /// A CA and one leaf it issued for `name`: (leaf cert PEM, leaf key PEM, CA PEM).
    fn issued(name: &str) -> (String, String, String) {
        let ca_key = rcgen::KeyPair::generate().unwrap();
        let mut p = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        let ca = p.self_signed(&ca_key).unwrap();
        let key = rcgen::KeyPair::generate().unwrap();
        let leaf = rcgen::CertificateParams::new(vec![name.to_string()]).unwrap().signed_by(&key, &ca, &ca_key).unwrap();
        (leaf.pem(), key.serialize_pem(), ca.pem())
    }

    #[test]
    fn configs_build_from_pem_bytes() {
        let (cert, key, ca) = issued("station");
        let id = Identity::from_pem(cert.as_bytes(), key.as_bytes(), ca.as_bytes()).unwrap();
        assert_eq!((id.chain.len(), id.roots.len()), (1, 1));
        server_config(id, &TransportParams::default()).unwrap();
        let id = Identity::from_pem(cert.as_bytes(), key.as_bytes(), ca.as_bytes()).unwrap();
        client_config(id, &TransportParams::default()).unwrap();
    }

    #[test]
    fn bad_pem_names_the_part() {
        let (cert, key, ca) = issued("station");
        let part = |r: Result<Identity, QuicConfigError>| match r {
            Err(QuicConfigError::Pem { part, .. }) => part,
            Err(e) => panic!("unexpected error {e}"),
            Ok(_) => panic!("bad PEM accepted"),
        };
        assert_eq!(part(Identity::from_pem(b"", key.as_bytes(), ca.as_bytes())), PemPart::CertChain);
        // A certificate where the key should be.
        assert_eq!(part(Identity::from_pem(cert.as_bytes(), cert.as_bytes(), ca.as_bytes())), PemPart::Key);
        assert_eq!(part(Identity::from_pem(cert.as_bytes(), key.as_bytes(), b"garbage")), PemPart::Ca);
        let msg = Identity::from_pem(b"", key.as_bytes(), ca.as_bytes()).err().unwrap().to_string();
        assert!(msg.starts_with("certificate chain: contains no certificate"), "{msg}");
    }
}
