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

pub mod pairing;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use protocol::messages::{CloudFrame, Hello, HelloReply, RoverMessage, StationMessage, Telemetry};
use protocol::session::pki::Role;
use protocol::config::{in_range, ConfigError};
use protocol::session::quic::{Identity, TlsFiles, TransportParams};
// The link I/O edge both ends share (PEM files, the clock, the control-stream tasks).
use link_io::control::{send_datagram_or_control, spawn_control_writer, spawn_record_reader, Record, RecordStream, StreamEnd};
use link_io::endpoint::bind_endpoint;
use link_io::pem::load_checked_identity;
use link_io::{LogLimiter, MonotonicClock};
use protocol::frame_fec::FrameAssembler;
use protocol::session::{answer_ping, FrameJob, JobOutcome, Skipped, StationSession, StationSessionConfig};
use protocol::wire;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc, watch};
use tokio::task::JoinHandle;

use crate::processor::{Decision, FrameContext, FrameProcessor, ProcessError};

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
    stop: watch::Sender<bool>,
    task: JoinHandle<()>,
}

struct Shared {
    config: ServerConfig,
    factory: ProcessorFactory,
    events: broadcast::Sender<ServerEvent>,
    stats: Arc<ServerStats>,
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
        let shared = Arc::new(Shared {
            config,
            factory,
            events: events.clone(),
            stats: stats.clone(),
            clock: MonotonicClock::new(),
            active: AtomicU64::new(0),
            handshaking: AtomicU64::new(0),
            refusal_log: std::sync::Mutex::new(LogLimiter::new(REFUSAL_LOG_INTERVAL_US)),
        });
        tracing::info!(%local_addr, "station listening");
        let task = tokio::spawn(accept_loop(endpoint.clone(), shared, stop_rx));
        Ok(Server { local_addr, endpoint, events, stats, stop, task })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// A receiver of everything that happens from now on (lagging receivers lose the oldest).
    pub fn subscribe(&self) -> broadcast::Receiver<ServerEvent> {
        self.events.subscribe()
    }

    pub fn stats(&self) -> &ServerStats {
        &self.stats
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

/// Messages from a connection's reader tasks to its main loop.
enum Inbound {
    Frame(CloudFrame, u64),
    Control(RoverMessage),
    Malformed(String),
}

async fn read_hello(control: &mut RecordStream) -> Result<Hello, String> {
    let rec = control.next_record().await.map_err(|e| match e {
        StreamEnd::Finished => "control stream ended before Hello".to_string(),
        e => e.to_string(),
    })?;
    match wire::decode_rover(&rec).map_err(|e| e.to_string())? {
        RoverMessage::Hello(h) => Ok(h),
        _ => Err("first message is not Hello".into()),
    }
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
    let reason = run_connection(&conn, send, control, session, hello, shared, &mut stop).await;
    tracing::info!(rover = %rover_id, %reason, "rover disconnected");
    let _ = shared.events.send(ServerEvent::RoverDisconnected { rover_id, reason });
    Ok(())
}

/// Output of one processing job on the blocking pool (no result: the frame
/// had gone stale by the time the blocking thread got to it).
type Job = JoinHandle<(Box<dyn FrameProcessor>, CloudFrame, u64, u64, Option<Result<Decision, ProcessError>>)>;

#[allow(clippy::too_many_arguments)]
async fn run_connection(
    conn: &quinn::Connection,
    control_send: quinn::SendStream,
    control_recv: RecordStream,
    mut session: StationSession,
    hello: Hello,
    shared: &Arc<Shared>,
    stop: &mut watch::Receiver<bool>,
) -> String {
    let clock = shared.clock;
    let rover_id = hello.rover_id.clone();
    let (in_tx, mut in_rx) = mpsc::channel::<Inbound>(64);
    // Control-stream writer: bounded; a rover that stops reading loses messages, not the server.
    let (ctl_tx, writer) = spawn_control_writer(control_send);
    let ctl_reader = spawn_record_reader(control_recv, wire::decode_rover, in_tx.clone(), |r| match r {
        Record::Message(m) => Some(Inbound::Control(m)),
        Record::Malformed(e) => Some(Inbound::Malformed(format!("control stream: {e}"))),
        // Framing is lost: nothing after this can be trusted.
        Record::End(StreamEnd::Framing(e)) => Some(Inbound::Malformed(format!("control stream framing: {e}"))),
        Record::End(_) => None,
    });
    // Frame streams: one task per stream (quinn caps concurrent streams at max_frame_streams).
    let frames = {
        let tx = in_tx.clone();
        let conn = conn.clone();
        // A stream that is still arriving this long after it opened is abandoned; a
        // frame that completes but is older than max_frame_age_ms is skipped by
        // the session, so this only bounds resources, never freshness.
        let read_timeout = Duration::from_millis(shared.config.session.max_frame_age_ms.max(1000));
        tokio::spawn(async move {
            while let Ok(mut s) = conn.accept_uni().await {
                let tx = tx.clone();
                tokio::spawn(async move {
                    let m = match tokio::time::timeout(read_timeout, s.read_to_end(wire::MAX_FRAME_MESSAGE)).await {
                        Ok(Ok(bytes)) => match wire::decode_frame_stream(&bytes) {
                            Ok(f) => Inbound::Frame(f, clock.now_us()),
                            Err(e) => Inbound::Malformed(format!("frame stream: {e}")),
                        },
                        // A reset stream is the rover dropping a late frame: normal.
                        Ok(Err(quinn::ReadToEndError::Read(quinn::ReadError::Reset(_)))) => return,
                        Ok(Err(e)) => Inbound::Malformed(format!("frame stream: {e}")),
                        Err(_) => {
                            let _ = s.stop(0u32.into());
                            return;
                        }
                    };
                    let _ = tx.send(m).await;
                });
            }
        })
    };
    let datagrams = {
        let tx = in_tx.clone();
        let conn = conn.clone();
        let stats = shared.stats.clone();
        tokio::spawn(async move {
            let mut assembler = FrameAssembler::default();
            while let Ok(d) = conn.read_datagram().await {
                let m = match wire::decode_rover(&d) {
                    Ok(RoverMessage::FrameChunk(c)) => {
                        let before = assembler.stats();
                        let r = assembler.push(c);
                        let after = assembler.stats();
                        stats.frames_recovered.fetch_add(after.frames_recovered - before.frames_recovered, Ordering::Relaxed);
                        stats.frames_incomplete.fetch_add(after.frames_abandoned - before.frames_abandoned, Ordering::Relaxed);
                        match r {
                            Ok(None) => continue,
                            Ok(Some(bytes)) => match wire::decode_frame_stream(&bytes) {
                                Ok(f) => Inbound::Frame(f, clock.now_us()),
                                Err(e) => Inbound::Malformed(format!("datagram frame: {e}")),
                            },
                            Err(e) => Inbound::Malformed(format!("datagram: {e}")),
                        }
                    }
                    Ok(RoverMessage::Hello(_)) | Ok(RoverMessage::Frame(_)) => Inbound::Malformed("datagram: unexpected message kind".into()),
                    Ok(m) => Inbound::Control(m),
                    Err(e) => Inbound::Malformed(format!("datagram: {e}")),
                };
                if tx.send(m).await.is_err() {
                    return;
                }
            }
        })
    };
    drop(in_tx);

    let send_station = |msg: &StationMessage| {
        let bytes = wire::encode_station(msg).expect("station messages are small");
        send_datagram_or_control(conn, &ctl_tx, bytes, msg.prefers_datagram());
    };

    let mut processor: Option<Box<dyn FrameProcessor>> = Some((shared.factory)(&hello));
    let mut job: Option<Job> = None;
    let reason = loop {
        let now = clock.now_us();
        // The session says which frame the free processor takes; the thread
        // only compares the start time with the deadline it was given.
        if let Some(FrameJob { frame, received_us, latency_s, stale_at_us }) = session.poll_job(now) {
            let mut p = processor.take().expect("processor is home when no job runs");
            let ctx = FrameContext { hello: hello.clone(), latency_s };
            job = Some(tokio::task::spawn_blocking(move || {
                let start = clock.now_us();
                let r = (!stale_at_us.is_some_and(|d| start > d)).then(|| p.process(&frame, &ctx));
                (p, frame, received_us, start, r)
            }));
        }
        while let Some(Skipped { sequence, why }) = session.poll_skipped() {
            shared.stats.frames_skipped.fetch_add(1, Ordering::Relaxed);
            let why = why.to_string();
            tracing::debug!(rover = %rover_id, seq = sequence, %why, "frame skipped");
            let _ = shared.events.send(ServerEvent::FrameSkipped { rover_id: rover_id.clone(), frame_sequence: sequence, why });
        }
        if let Some(cmd) = session.poll_command(now) {
            send_station(&StationMessage::Steer(cmd));
            shared.stats.commands_sent.fetch_add(1, Ordering::Relaxed);
        }
        if let Some(p) = session.poll_ping(now) {
            send_station(&StationMessage::Ping(p));
        }
        let wake = session.next_wakeup_us(now);
        let job_done = async {
            match job.as_mut() {
                Some(j) => j.await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = stop.changed() => break "station shutting down".to_string(),
            e = conn.closed() => break e.to_string(),
            _ = tokio::time::sleep_until(tokio::time::Instant::from_std(clock.instant_at(wake))) => {}
            r = job_done => {
                job = None;
                let (p, frame, rx_us, start_us, result) = match r {
                    Ok(v) => v,
                    Err(e) => break format!("processor panicked: {e}"),
                };
                processor = Some(p);
                let now = clock.now_us();
                let outcome = match &result {
                    None => JobOutcome::NotStarted,
                    Some(Ok(d)) => JobOutcome::Decided { twist: d.twist, reason: d.reason, obstacles: d.obstacles as u32 },
                    Some(Err(e)) => JobOutcome::Failed(e.to_string()),
                };
                if let Some((timing, cmd)) = session.on_job_done(frame.sequence, rx_us, outcome, now) {
                    // Timing first, then the command; the rover accounts latency
                    // whichever arrives first (the session repeats the command soon).
                    send_station(&StationMessage::FrameTiming(timing));
                    send_station(&StationMessage::Steer(cmd));
                    shared.stats.commands_sent.fetch_add(1, Ordering::Relaxed);
                }
                match result {
                    None => {}
                    Some(Ok(d)) => {
                        shared.stats.frames_processed.fetch_add(1, Ordering::Relaxed);
                        let capture_local = session.clock().to_local(frame.capture_us);
                        let ms = |us: u64| us as f64 / 1000.0;
                        let rec = FrameRecord {
                            rover_id: rover_id.clone(),
                            frame_sequence: frame.sequence,
                            capture_to_sent_ms: ms(frame.sent_us.saturating_sub(frame.capture_us)),
                            capture_to_received_ms: capture_local.map(|c| ms(rx_us.saturating_sub(c))),
                            capture_to_command_ms: capture_local.map(|c| ms(now.saturating_sub(c))),
                            processing_ms: ms(now.saturating_sub(start_us)),
                            received_to_command_ms: ms(now.saturating_sub(rx_us)),
                            twist: d.twist,
                            reason: d.reason,
                            obstacles: d.obstacles,
                            payload_bytes: frame.payload.len(),
                            width: frame.width,
                            height: frame.height,
                        };
                        tracing::debug!(rover = %rover_id, seq = frame.sequence, processing_ms = rec.processing_ms,
                            capture_to_command_ms = ?rec.capture_to_command_ms, reason = ?d.reason, "frame processed");
                        let _ = shared.events.send(ServerEvent::FrameProcessed(rec));
                    }
                    // The session answered it with a stop rather than repeat an old decision.
                    Some(Err(e)) => tracing::warn!(rover = %rover_id, seq = frame.sequence, error = %e, "processing failed"),
                }
            }
            m = in_rx.recv() => {
                let Some(m) = m else { break "connection tasks ended".to_string() };
                let now = clock.now_us();
                match m {
                    Inbound::Frame(frame, rx_us) => {
                        shared.stats.frames_received.fetch_add(1, Ordering::Relaxed);
                        if let Some(late) = session.offer_frame(frame, rx_us, now) {
                            send_station(&StationMessage::FrameTiming(late));
                        }
                    }
                    Inbound::Control(RoverMessage::Ping(p)) => send_station(&StationMessage::Pong(answer_ping(p, now))),
                    Inbound::Control(RoverMessage::Pong(p)) => {
                        if let Err(e) = session.on_pong(p, now) {
                            tracing::debug!(rover = %rover_id, error = %e, "pong ignored");
                        }
                    }
                    Inbound::Control(RoverMessage::Telemetry(t)) => {
                        if let Some(l) = t.last_latency {
                            tracing::debug!(rover = %rover_id, frame = l.frame_sequence,
                                capture_to_applied_ms = l.command_applied_us.saturating_sub(l.capture_us) as f64 / 1000.0,
                                "rover latency");
                        }
                        let _ = shared.events.send(ServerEvent::Telemetry { rover_id: rover_id.clone(), telemetry: t });
                    }
                    Inbound::Control(other) => {
                        let kind = match other { RoverMessage::Hello(_) => "duplicate Hello", _ => "frame on the control stream" };
                        if malformed(&mut session, shared, &rover_id, kind.into(), now) {
                            break "too many malformed messages".into();
                        }
                    }
                    Inbound::Malformed(detail) => {
                        if malformed(&mut session, shared, &rover_id, detail, now) {
                            break "too many malformed messages".into();
                        }
                    }
                }
            }
        }
    };
    conn.close(0u32.into(), reason.as_bytes());
    for t in [writer, ctl_reader, frames, datagrams] {
        t.abort();
    }
    if let Some(j) = job {
        // Let the processor finish on its thread; nothing waits for it.
        drop(j);
    }
    reason
}

fn malformed(session: &mut StationSession, shared: &Shared, rover_id: &str, detail: String, now: u64) -> bool {
    shared.stats.malformed.fetch_add(1, Ordering::Relaxed);
    tracing::debug!(rover = %rover_id, %detail, "malformed message");
    let _ = shared.events.send(ServerEvent::Malformed { rover_id: rover_id.to_string(), detail });
    session.on_malformed(now)
}
