//! QUIC link server: pairing, mutual TLS, frame intake, command output.
//!
//! One [`Server`] accepts any number of rovers. Each connection gets:
//! - a control bi-stream the rover opens first (Hello → HelloReply, then
//!   telemetry, pings and the command fallback), length-prefixed via `protocol::wire`;
//! - frames as Reed–Solomon-coded datagrams (rebuilt by
//!   `protocol::frame_fec::FrameAssembler`) or on uni streams, one frame per
//!   stream; only the newest fresh frame is kept (a capacity-1 slot) and
//!   handed to the rover's own [`FrameProcessor`] on a blocking thread;
//! - commands back as datagrams at ≥ 20 Hz (control-stream fallback when
//!   datagrams are unavailable), decided by `protocol::session::StationSession`.
//!
//! The rover's certificate must be issued by the station CA ([`pairing`]) and
//! name the rover id its Hello claims.
//!
//! Files: this one accepts connections (handshake limits, Retry, refusals);
//! `connection` runs one rover's connection; `config` is the `[link]` table.

mod config;
mod connection;
pub mod pairing;

pub use config::ServerConfig;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use link_io::control::RecordStream;
use link_io::endpoint::bind_endpoint;
use link_io::{LogLimiter, MonotonicClock};
use protocol::config::ConfigError;
use protocol::messages::{Hello, HelloReply, StationMessage, Telemetry};
use protocol::session::quic::Identity;
use protocol::session::StationSession;
use protocol::wire;
use serde::Serialize;
use tokio::sync::{broadcast, watch};
use tokio::task::JoinHandle;

use connection::{read_hello, run_connection};

use crate::live::LiveRovers;
use crate::processor::FrameProcessor;

/// Errors starting or running the server.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    // The inner error says "tls: …" itself.
    #[error(transparent)]
    Tls(#[from] protocol::session::quic::QuicConfigError),
    #[error("bind {addr}: {detail}")]
    Bind { addr: SocketAddr, detail: String },
}

/// Makes the processor for a newly accepted rover.
pub type ProcessorFactory = Arc<dyn Fn(&Hello) -> Box<dyn FrameProcessor> + Send + Sync>;

/// One processed frame, as the server saw it (all times in ms).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameRecord {
    pub rover_id: String,
    pub frame_sequence: u64,
    /// Capture → handed to the link on the rover (encoding and waiting for the
    /// previous frame; exact, both times are on the rover clock).
    pub capture_to_sent_ms: f64,
    /// Capture → received at the station (None before the clock offset is known).
    pub capture_to_received_ms: Option<f64>,
    /// Capture → command issued.
    pub capture_to_command_ms: Option<f64>,
    /// Time in the processor.
    pub processing_ms: f64,
    /// Received → command issued (queueing + processing).
    pub received_to_command_ms: f64,
    pub twist: protocol::messages::Twist,
    pub reason: protocol::messages::SteerReason,
    pub obstacles: usize,
    /// Payload size of the frame (bytes) and its image size.
    pub payload_bytes: usize,
    pub width: u32,
    pub height: u32,
}

/// What happens on the server, for the demo, tests and logs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum ServerEvent {
    RoverConnected { rover_id: String, remote: SocketAddr },
    RoverDisconnected { rover_id: String, reason: String },
    /// A connection was refused (TLS, Hello, capacity).
    Refused { remote: SocketAddr, reason: String },
    FrameProcessed(FrameRecord),
    /// A frame was not processed: out of order, stale, superseded or broken.
    FrameSkipped { rover_id: String, frame_sequence: u64, why: String },
    Telemetry { rover_id: String, telemetry: Telemetry },
    /// A malformed message from a rover (ignored).
    Malformed { rover_id: String, detail: String },
}

/// Counters since the server started.
#[derive(Debug, Default)]
pub struct ServerStats {
    pub connections: AtomicU64,
    pub refused: AtomicU64,
    pub frames_received: AtomicU64,
    pub frames_processed: AtomicU64,
    pub frames_skipped: AtomicU64,
    /// Datagram frames that needed recovery shards (some original shard was lost).
    pub frames_recovered: AtomicU64,
    /// Datagram frames never completed (too many shards lost, or overtaken by a newer frame).
    pub frames_incomplete: AtomicU64,
    pub commands_sent: AtomicU64,
    pub malformed: AtomicU64,
}

/// A running server.
pub struct Server {
    local_addr: SocketAddr,
    endpoint: quinn::Endpoint,
    events: broadcast::Sender<ServerEvent>,
    stats: Arc<ServerStats>,
    live: LiveRovers,
    stop: watch::Sender<bool>,
    task: JoinHandle<()>,
}

struct Shared {
    config: ServerConfig,
    factory: ProcessorFactory,
    events: broadcast::Sender<ServerEvent>,
    stats: Arc<ServerStats>,
    live: LiveRovers,
    clock: MonotonicClock,
    /// Rovers whose Hello was accepted (bounded by `max_rovers`).
    active: AtomicU64,
    /// Connections still in TLS or Hello (bounded by `max_handshakes`).
    handshaking: AtomicU64,
    /// Refusal warnings, rate-limited (a flood must not flood the log).
    refusal_log: std::sync::Mutex<LogLimiter>,
}

impl Server {
    /// Validates the config, loads the pairing identity, binds and starts accepting rovers.
    pub async fn start(config: ServerConfig, factory: ProcessorFactory) -> Result<Server, LinkError> {
        config.validate()?;
        let (id, _) = config.load_identity()?;
        Server::start_with(config, id, factory).await
    }

    /// [`start`](Self::start) for a config already checked (`StationConfig::load`).
    pub async fn start_with(config: ServerConfig, id: Identity, factory: ProcessorFactory) -> Result<Server, LinkError> {
        let ecfg = protocol::session::quic::station_endpoint_config(&id.key);
        let qcfg = protocol::session::quic::server_config(id, &config.transport)?;
        let endpoint = bind_endpoint(config.listen, Some(qcfg), Some(ecfg), config.transport.udp_buffer_kib as usize * 1024)
            .map_err(|e| LinkError::Bind { addr: config.listen, detail: e.to_string() })?;
        let local_addr = endpoint.local_addr().map_err(|e| LinkError::Bind { addr: config.listen, detail: e.to_string() })?;
        let (events, _) = broadcast::channel(1024);
        let stats = Arc::new(ServerStats::default());
        let (stop, stop_rx) = watch::channel(false);
        let live = LiveRovers::new(&config.station_id);
        let shared = Arc::new(Shared {
            config,
            factory,
            events: events.clone(),
            stats: stats.clone(),
            live: live.clone(),
            clock: MonotonicClock::new(),
            active: AtomicU64::new(0),
            handshaking: AtomicU64::new(0),
            refusal_log: std::sync::Mutex::new(LogLimiter::new(REFUSAL_LOG_INTERVAL_US)),
        });
        tracing::info!(%local_addr, "station listening");
        let task = tokio::spawn(accept_loop(endpoint.clone(), shared, stop_rx));
        Ok(Server { local_addr, endpoint, events, stats, live, stop, task })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Whether the accept loop still runs (it ends only on shutdown or a bug):
    /// the service's health for systemd's watchdog.
    pub fn is_accepting(&self) -> bool {
        !self.task.is_finished()
    }

    /// A receiver of everything that happens from now on (lagging receivers lose the oldest).
    pub fn subscribe(&self) -> broadcast::Receiver<ServerEvent> {
        self.events.subscribe()
    }

    pub fn stats(&self) -> &ServerStats {
        &self.stats
    }

    /// What the server knows now of each rover, and the operator's controls.
    pub fn live(&self) -> &LiveRovers {
        &self.live
    }

    /// Closes every connection and stops accepting.
    pub async fn shutdown(self) {
        let _ = self.stop.send(true);
        self.endpoint.close(0u32.into(), b"station shutting down");
        let _ = self.task.await;
        self.endpoint.wait_idle().await;
    }
}

/// Runs a server until `shutdown` completes.
pub async fn serve(config: ServerConfig, factory: ProcessorFactory, shutdown: impl Future<Output = ()>) -> Result<(), LinkError> {
    let server = Server::start(config, factory).await?;
    shutdown.await;
    server.shutdown().await;
    Ok(())
}

async fn accept_loop(endpoint: quinn::Endpoint, shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    loop {
        let incoming = tokio::select! {
            i = endpoint.accept() => match i { Some(i) => i, None => break },
            _ = stop.changed() => break,
        };
        let remote = incoming.remote_address();
        let handshaking = shared.handshaking.load(Ordering::Relaxed);
        if handshaking >= shared.config.max_handshakes as u64 {
            incoming.refuse();
            refuse(&shared, remote, "too many unfinished handshakes (max_handshakes)".into());
            continue;
        }
        if handshaking >= shared.config.handshake_retry_above as u64 && !incoming.remote_address_validated() {
            // Stateless: a client that never answers costs nothing more.
            if incoming.may_retry() {
                let _ = incoming.retry();
                continue;
            }
        }
        // Counted here, before the task runs, so a burst cannot outrun the bound.
        shared.handshaking.fetch_add(1, Ordering::Relaxed);
        let shared = shared.clone();
        let stop = stop.clone();
        tokio::spawn(async move {
            // Released on drop, so even a panicking connection task frees its place.
            let handshake = Slot::taken(&shared.handshaking);
            let r = handle_connection(incoming, &shared, stop, handshake).await;
            match r {
                Ok(()) => {}
                Err(Refusal(reason)) => refuse(&shared, remote, reason),
            }
        });
    }
}

/// One connection's place in a bounded count (`max_rovers` or
/// `max_handshakes`), given back when dropped.
struct Slot<'a>(&'a AtomicU64);

impl<'a> Slot<'a> {
    /// The guard of a place already counted in `count`.
    fn taken(count: &'a AtomicU64) -> Self {
        Slot(count)
    }
    /// Takes a place only if fewer than `max` are taken.
    fn try_take(count: &'a AtomicU64, max: u64) -> Option<Self> {
        count.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < max).then_some(n + 1)).ok().map(|_| Slot(count))
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// One refusal warning per this interval (µs); the rest are counted.
const REFUSAL_LOG_INTERVAL_US: u64 = 1_000_000;

/// Peer-supplied text quoted in a refusal is cut to this many characters, so a
/// hostile Hello cannot inflate the HelloReply past the message size limit.
const QUOTE_MAX_CHARS: usize = 64;

fn clip(s: &str) -> String {
    s.chars().take(QUOTE_MAX_CHARS).collect()
}

fn refuse(shared: &Shared, remote: SocketAddr, reason: String) {
    let verdict = shared.refusal_log.lock().map(|mut l| l.allow(shared.clock.now_us())).unwrap_or(None);
    if let Some(suppressed) = verdict {
        tracing::warn!(%remote, %reason, suppressed, "connection refused");
    }
    shared.stats.refused.fetch_add(1, Ordering::Relaxed);
    let _ = shared.events.send(ServerEvent::Refused { remote, reason });
}

struct Refusal(String);

/// Checks the client certificate names `rover_id` (its subjectAltName). The
/// TLS layer already checked it chains to the station CA.
fn cert_names_rover(conn: &quinn::Connection, rover_id: &str) -> Result<(), String> {
    let certs = conn
        .peer_identity()
        .and_then(|i| i.downcast::<Vec<rustls::pki_types::CertificateDer<'static>>>().ok())
        .ok_or("no client certificate")?;
    let leaf = certs.first().ok_or("empty client certificate chain")?;
    let ee = webpki::EndEntityCert::try_from(leaf).map_err(|e| format!("client certificate: {e}"))?;
    let name = rustls::pki_types::ServerName::try_from(rover_id).map_err(|_| format!("rover id {:?} is not a DNS name", clip(rover_id)))?;
    ee.verify_is_valid_for_subject_name(&name)
        .map_err(|_| format!("client certificate is not issued to rover {rover_id:?}"))
}

async fn handle_connection(incoming: quinn::Incoming, shared: &Arc<Shared>, mut stop: watch::Receiver<bool>, handshake: Slot<'_>) -> Result<(), Refusal> {
    let remote = incoming.remote_address();
    let hs = Duration::from_millis(shared.config.handshake_timeout_ms);
    let conn = match tokio::time::timeout(hs, incoming).await {
        Ok(Ok(c)) => c,
        Ok(Err(e)) => return Err(Refusal(format!("handshake: {e}"))),
        Err(_) => return Err(Refusal("handshake timed out".into())),
    };
    let (mut send, recv) = match tokio::time::timeout(hs, conn.accept_bi()).await {
        Ok(Ok(s)) => s,
        Ok(Err(e)) => return Err(Refusal(format!("control stream: {e}"))),
        Err(_) => {
            conn.close(1u32.into(), b"no control stream");
            return Err(Refusal("no control stream within the handshake timeout".into()));
        }
    };
    let mut control = RecordStream::new(recv);
    let hello = match tokio::time::timeout(hs, read_hello(&mut control)).await {
        Ok(Ok(h)) => h,
        Ok(Err(e)) => {
            conn.close(2u32.into(), b"bad hello");
            return Err(Refusal(e));
        }
        Err(_) => {
            conn.close(2u32.into(), b"no hello");
            return Err(Refusal("no Hello within the handshake timeout".into()));
        }
    };
    let clock = shared.clock;
    let mut session = StationSession::new(shared.config.session.clone(), clock.now_us()).map_err(|e| Refusal(e.to_string()))?;
    // Only a rover that passed TLS and Hello takes one of `max_rovers`.
    let mut rover_slot = None;
    let mut reply = match cert_names_rover(&conn, &hello.rover_id) {
        Ok(()) => match Slot::try_take(&shared.active, shared.config.max_rovers as u64) {
            Some(s) => {
                rover_slot = Some(s);
                session.on_hello(hello.clone(), clock.now_us())
            }
            None => HelloReply::Rejected { reason: format!("station at max_rovers ({})", shared.config.max_rovers) },
        },
        Err(reason) => HelloReply::Rejected { reason },
    };
    drop(handshake);
    if let HelloReply::Accepted { station_id, .. } = &mut reply {
        station_id.clone_from(&shared.config.station_id);
    }
    let reply_bytes = wire::encode_station(&StationMessage::HelloReply(reply.clone()))
        .map_err(|e| Refusal(format!("hello from {:?}: reply not encodable: {e}", clip(&hello.rover_id))))?;
    let _ = send.write_all(&wire::length_prefixed(&reply_bytes)).await;
    if let HelloReply::Rejected { reason } = reply {
        let _ = send.finish();
        // Give the reply a moment to reach the rover before closing.
        tokio::time::sleep(Duration::from_millis(100)).await;
        conn.close(3u32.into(), b"rejected");
        return Err(Refusal(format!("hello from {:?}: {reason}", clip(&hello.rover_id))));
    }
    let _rover_slot = rover_slot;
    let rover_id = hello.rover_id.clone();
    shared.stats.connections.fetch_add(1, Ordering::Relaxed);
    tracing::info!(%remote, rover = %rover_id, "rover connected");
    let _ = shared.events.send(ServerEvent::RoverConnected { rover_id: rover_id.clone(), remote });
    let live = shared.live.connect(&rover_id, &hello.camera_model, Some(remote));
    let reason = run_connection(&conn, send, control, session, hello, shared, &mut stop, live).await;
    tracing::info!(rover = %rover_id, %reason, "rover disconnected");
    let _ = shared.events.send(ServerEvent::RoverDisconnected { rover_id, reason });
    Ok(())
}

