//! QUIC link client: connects to the station, streams frames, applies commands.
//!
//! [`run_agent`] wires three parts around the sans-IO
//! [`RoverSession`](protocol::session::RoverSession), which makes every decision:
//! - a **source thread** pulls frames from the blocking [`FrameSource`] and
//!   publishes only the newest (a `watch` slot: latest frame wins);
//! - a **drive thread** applies the session's [`DriveOutput`] to the
//!   [`DriveBackend`] through a latest-value slot (a slow backend never
//!   delays a stop behind older twists);
//! - the **async loop** dials (backoff forever), sends one frame at a time
//!   (cancelled when past its deadline), receives commands as datagrams or on
//!   the control stream, answers pings and sends telemetry.
//!
//! A frame travels either as Reed–Solomon-coded QUIC datagrams
//! ([`FrameTransport::Datagrams`], the default: a lost packet costs a recovery
//! shard, not a retransmission round trip; see `protocol::frame_fec`) or on
//! its own uni stream ([`FrameTransport::Stream`], reset when not acknowledged
//! by its deadline). Frames too large for datagrams, or a peer without them,
//! fall back to a stream.
//!
//! Frames are stamped with the agent's clock when the source hands them over
//! (a replay's recorded times say nothing about staleness now).
//!
//! Files: this one is the loop; `dial` makes one connection attempt,
//! `frame_send` carries out one [`FrameSend`](protocol::session::FrameSend),
//! `config` is the `[link]` table.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use link_io::control::{self, Record, StreamEnd};
use link_io::MonotonicClock;
use protocol::config::ConfigError;
use protocol::messages::{FrameLatency, Hello, RoverMessage, StationMessage, PROTOCOL_VERSION};
use protocol::session::{answer_ping, CommandReject, DriveOutput, FrameAction, FrameCarriage, PathInfo, RoverSession};
use protocol::wire;
use serde::Serialize;
use tokio::sync::{mpsc, oneshot, watch};

mod config;
mod dial;
mod frame_send;

pub use config::{AgentConfig, FrameTransport};

use dial::{dial, DialError, DialFuture, Dialed};
use frame_send::start_frame_send;

use crate::drive::thread::DriveThread;
use crate::drive::DriveBackend;
use crate::source::{Frame, FrameSource, SourceError};

/// A drive thread that has not taken a command for this long (µs) is stalled
/// (a blocked serial write): the systemd watchdog is no longer pinged.
const DRIVE_STALL_US: u64 = 1_000_000;

/// Errors that end [`run_agent`] (link failures never do: it reconnects).
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    // The inner error says "tls: …" itself.
    #[error(transparent)]
    Tls(#[from] protocol::session::quic::QuicConfigError),
    // Not `#[from]`: that makes it the error's source, and a chain printer repeats it.
    #[error("source: {0}")]
    Source(SourceError),
    #[error("endpoint: {0}")]
    Endpoint(String),
    /// A thread or task of the agent panicked; the drive was stopped first.
    #[error("{0}")]
    Panicked(String),
}

impl From<SourceError> for AgentError {
    fn from(e: SourceError) -> Self {
        AgentError::Source(e)
    }
}

/// What happened during [`run_agent`].
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunSummary {
    pub frames_captured: u64,
    pub frames_sent: u64,
    /// Frames replaced by a newer one before they could be sent.
    pub frames_dropped: u64,
    /// Frames given up past their deadline (stream reset, or datagrams not all queued in time).
    pub frames_reset: u64,
    /// Of `frames_sent`, those sent as erasure-coded datagrams (the rest went on streams).
    pub frames_as_datagrams: u64,
    /// The last packet-loss estimate the recovery shards were sized for.
    pub loss_estimate: Option<f64>,
    pub commands_applied: u64,
    pub commands_rejected: u64,
    /// Successful handshakes.
    pub connections: u64,
    pub connect_failures: u64,
    /// Degradation level at the end (0 = full quality) and the highest used.
    pub final_level: usize,
    pub max_level: usize,
    /// True if the run ended because the source ran out of frames.
    pub source_ended: bool,
    pub last_latency: Option<FrameLatency>,
}

/// A frame as the source thread hands it over, stamped on the agent clock.
struct Captured {
    frame: Frame,
    at_us: u64,
}

enum SourceEvent {
    Ended,
    Failed(SourceError),
}

/// How the run ends when the source thread is gone: its last event says why;
/// none at all means it panicked.
fn source_gone(ev: Option<SourceEvent>, summary: &mut RunSummary) -> Result<(), AgentError> {
    match ev {
        Some(SourceEvent::Ended) => {
            summary.source_ended = true;
            Ok(())
        }
        Some(SourceEvent::Failed(e)) => Err(AgentError::Source(e)),
        None => Err(AgentError::Panicked("the source thread died (panicked)".into())),
    }
}

fn spawn_source(
    mut source: Box<dyn FrameSource>,
    clock: MonotonicClock,
    tx: watch::Sender<Option<Arc<Captured>>>,
    events: mpsc::UnboundedSender<SourceEvent>,
    stop: Arc<AtomicBool>,
    captured: Arc<AtomicU64>,
    odometry: Option<crate::drive::OdometryFeed>,
) {
    std::thread::Builder::new()
        .name("source".into())
        .spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match source.next_frame() {
                    Ok(Some(mut frame)) => {
                        let at_us = clock.now_us();
                        // A camera knows no pose: the drive's wheel odometry, when it reports one.
                        if frame.odometry.is_none() {
                            frame.odometry = odometry.as_ref().and_then(|f| f());
                        }
                        captured.fetch_add(1, Ordering::Relaxed);
                        if tx.send(Some(Arc::new(Captured { frame, at_us }))).is_err() {
                            return;
                        }
                    }
                    Ok(None) => {
                        let _ = events.send(SourceEvent::Ended);
                        return;
                    }
                    // The session's camera-stall timer stops the rover; keep asking.
                    Err(SourceError::Stalled { timeout_ms, detail }) => {
                        tracing::warn!(timeout_ms, %detail, "camera stalled");
                    }
                    Err(e) => {
                        let _ = events.send(SourceEvent::Failed(e));
                        return;
                    }
                }
            }
        })
        .expect("spawn source thread");
}

/// Events from one connection's tasks, tagged with its generation.
enum LinkEvent {
    Station(StationMessage),
    Malformed(String),
    Closed(String),
    /// A frame is written into the transport (`Ok(true)`: as datagrams).
    FrameDone { seq: u64, ok: Result<bool, String> },
    /// A written frame was not acknowledged by its deadline and was reset.
    FrameExpired { seq: u64 },
}

/// A live connection and its tasks.
struct Live {
    generation: u64,
    conn: quinn::Connection,
    ctl_tx: mpsc::Sender<Vec<u8>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    in_flight: Option<(u64, oneshot::Sender<()>)>,
}

impl Live {
    fn send(&self, msg: &RoverMessage) {
        let Ok(bytes) = wire::encode_rover(msg) else { return };
        control::send_datagram_or_control(&self.conn, &self.ctl_tx, bytes, msg.prefers_datagram());
    }
    fn close(self, why: &str) {
        self.conn.close(0u32.into(), why.as_bytes());
        for t in self.tasks {
            t.abort();
        }
    }
}

/// Closes the live connection (the session already counts it lost) and
/// forgets the frame waiting for it.
fn drop_live(live: &mut Option<Live>, pending: &mut Option<Arc<Captured>>, why: &str) {
    *pending = None;
    if let Some(l) = live.take() {
        l.close(why);
    }
}

fn start_live(d: Dialed, generation: u64, ev_tx: mpsc::UnboundedSender<(u64, LinkEvent)>) -> Live {
    let Dialed { conn, send, control, .. } = d;
    let (ctl_tx, writer) = control::spawn_control_writer(send);
    let reader_task = control::spawn_record_reader(control, wire::decode_station, ev_tx.clone(), move |r| {
        let ev = match r {
            Record::Message(m) => LinkEvent::Station(m),
            Record::Malformed(e) => LinkEvent::Malformed(format!("control stream: {e}")),
            Record::End(StreamEnd::Framing(e)) => LinkEvent::Closed(format!("control stream framing: {e}")),
            Record::End(StreamEnd::Finished) => LinkEvent::Closed("station ended the control stream".into()),
            Record::End(StreamEnd::Read(e)) => LinkEvent::Closed(e.to_string()),
        };
        Some((generation, ev))
    });
    let datagrams = {
        let tx = ev_tx.clone();
        let conn = conn.clone();
        tokio::spawn(async move {
            loop {
                match conn.read_datagram().await {
                    Ok(d) => {
                        let ev = match wire::decode_station(&d) {
                            Ok(m) => LinkEvent::Station(m),
                            Err(e) => LinkEvent::Malformed(format!("datagram: {e}")),
                        };
                        let _ = tx.send((generation, ev));
                    }
                    Err(e) => {
                        let _ = tx.send((generation, LinkEvent::Closed(e.to_string())));
                        return;
                    }
                }
            }
        })
    };
    Live { generation, conn, ctl_tx, tasks: vec![writer, reader_task, datagrams], in_flight: None }
}

fn client_endpoint(station: SocketAddr, buffer_bytes: usize) -> Result<quinn::Endpoint, AgentError> {
    let bind: SocketAddr = match station {
        SocketAddr::V4(a) if a.ip().is_loopback() => "127.0.0.1:0",
        SocketAddr::V4(_) => "0.0.0.0:0",
        SocketAddr::V6(a) if a.ip().is_loopback() => "[::1]:0",
        SocketAddr::V6(_) => "[::]:0",
    }
    .parse()
    .expect("literal");
    link_io::endpoint::bind_endpoint(bind, None, None, buffer_bytes).map_err(|e| AgentError::Endpoint(format!("bind {bind}: {e}")))
}

/// Runs the agent until `shutdown` completes, the source ends, or the source
/// fails. Link failures are not errors: the rover stops and reconnects with
/// backoff, forever. The drive is always left stopped.
pub async fn run_agent(
    config: AgentConfig,
    source: Box<dyn FrameSource>,
    drive: Box<dyn DriveBackend>,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, AgentError> {
    config.validate()?;
    let (identity, _) = config.load_identity()?;
    run_agent_with(config, identity, source, drive, shutdown).await
}

/// [`run_agent`] for a config already checked, with its pairing identity
/// loaded (`RoverConfig::load`): nothing is read or validated again.
pub async fn run_agent_with(
    config: AgentConfig,
    identity: protocol::session::quic::Identity,
    source: Box<dyn FrameSource>,
    drive: Box<dyn DriveBackend>,
    shutdown: impl Future<Output = ()>,
) -> Result<RunSummary, AgentError> {
    let client_cfg = protocol::session::quic::client_config(identity, &config.transport)?;
    let endpoint = client_endpoint(config.station, config.transport.udp_buffer_kib as usize * 1024)?;
    let clock = MonotonicClock::new();
    let info = source.info();
    // Datagrams switched off on this end means streams for frames too.
    let carriage = FrameCarriage { transport: config.frame_transport, fec: config.fec.clone(), datagrams_enabled: config.transport.datagrams };
    let mut session = RoverSession::new(config.session.clone(), info.fps.unwrap_or(30.0), clock.now_us())
        .map_err(|e| AgentError::Config(ConfigError::new("", e.to_string()).within("session")))?
        .with_carriage(carriage);
    let hello = Hello {
        protocol_version: PROTOCOL_VERSION,
        rover_id: config.rover_id.clone(),
        camera_model: info.camera_model.clone(),
        intrinsics: info.intrinsics,
        extrinsics: info.extrinsics,
        depth_unit_m: info.depth_unit_m,
        codecs: config.codecs.clone(),
    };

    // From here on, however this function ends (return, error, panic, its
    // future dropped), dropping `drive_thread` stops the motors.
    let odometry = drive.odometry_feed();
    let drive_thread = DriveThread::spawn(drive, Arc::new(move || clock.now_us()))
        .map_err(|e| AgentError::Endpoint(format!("spawn drive thread: {e}")))?;
    let (frame_tx, mut frame_rx) = watch::channel::<Option<Arc<Captured>>>(None);
    let (src_ev_tx, mut src_ev_rx) = mpsc::unbounded_channel();
    let stop_source = Arc::new(AtomicBool::new(false));
    let captured = Arc::new(AtomicU64::new(0));
    spawn_source(source, clock, frame_tx, src_ev_tx, stop_source.clone(), captured.clone(), odometry);
    // Unbounded but self-limiting: each task emits a handful of events per datagram/stream it reads.
    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel::<(u64, LinkEvent)>();

    let mut summary = RunSummary::default();
    let mut live: Option<Live> = None;
    let mut connecting: Option<DialFuture> = None;
    let mut generation = 0u64;
    let mut pending: Option<Arc<Captured>> = None;
    let mut last_seq: Option<u64> = None;
    let mut last_out: Option<DriveOutput> = None;
    let mut last_apply_us = 0u64;
    let drive_interval_us = config.drive_interval_ms * 1000;
    let mut result: Result<(), AgentError> = Ok(());
    // Why the rover does not drive, at warn, but not once per datagram.
    let mut reject_log = link_io::LogLimiter::new(2_000_000);
    let mut connect_log = link_io::LogLimiter::new(5_000_000);
    // systemd (Type=notify): ready now; the watchdog is pinged from this loop
    // only while the drive thread keeps up, so a wedged loop or motor port gets
    // the agent killed and restarted (and the unit's ExecStopPost stops the motors).
    let mut service = link_io::service::ServiceNotifier::from_env();
    service.ready(&format!("dialing {}", config.station));
    // What the last STATUS said: connected or dialing (READY said dialing).
    let mut status_linked = false;
    let mut drive_stall_log = link_io::LogLimiter::new(5_000_000);
    tokio::pin!(shutdown);

    loop {
        let now = clock.now_us();
        if live.is_none() && connecting.is_none() && session.poll_connect(now) {
            let h = session.on_connected(hello.clone(), now);
            tracing::debug!(station = %config.station, "dialing");
            let answer_within = Duration::from_millis(config.session.dial_answer_ms);
            connecting = Some(Box::pin(dial(endpoint.clone(), client_cfg.clone(), config.station, config.server_name.clone(), h, answer_within)));
        }
        if connecting.is_some() && session.poll_handshake_timeout(now) {
            connecting = None;
            summary.connect_failures += 1;
            tracing::warn!("handshake timed out");
        }
        if live.is_some() && session.poll_link_silence(now) {
            tracing::warn!(silence_ms = config.session.link_silence_ms, "nothing from the station: redialing");
            drop_live(&mut live, &mut pending, "silent");
        }
        if let Some(l) = live.as_mut() {
            if let Some(FrameAction::Reset(seq)) = session.poll_frame_deadline(now) {
                if let Some((s, cancel)) = l.in_flight.take() {
                    debug_assert_eq!(s, seq);
                    let _ = cancel.send(());
                }
                session.on_frame_reset(seq, now);
                tracing::debug!(seq, level = session.level_index(), "frame reset past deadline");
            }
            if pending.as_ref().is_some_and(|c| session.can_send_frame(c.at_us)) {
                let c = pending.take().expect("checked");
                let st = l.conn.stats();
                let path = PathInfo { max_datagram_size: l.conn.max_datagram_size(), sent_packets: st.path.sent_packets, lost_packets: st.path.lost_packets };
                let send = session.start_frame(c.frame.sequence, c.at_us, now, path);
                start_frame_send(l, c, send, clock, ev_tx.clone());
            }
            if let Some(p) = session.poll_ping(now) {
                l.send(&RoverMessage::Ping(p));
            }
            if let Some(t) = session.poll_telemetry(now) {
                l.send(&RoverMessage::Telemetry(t));
            }
        }
        summary.max_level = summary.max_level.max(session.level_index());
        let out = session.drive(now);
        if last_out != Some(out) || now.saturating_sub(last_apply_us) >= drive_interval_us {
            if last_out.map(|o| o.state) != Some(out.state) {
                tracing::info!(state = ?out.state, linear = out.twist.linear_mps, angular = out.twist.angular_radps, "drive");
            }
            drive_thread.put(out, now);
            last_out = Some(out);
            last_apply_us = now;
        }

        if drive_thread.latched() {
            result = Err(AgentError::Panicked(format!("drive thread ({}) stopped: a panic in the agent", drive_thread.backend_name())));
            break;
        }
        let drive_keeping_up = drive_thread.keeping_up(now, DRIVE_STALL_US);
        if drive_keeping_up {
            service.watchdog(now);
        } else if let Some(suppressed) = drive_stall_log.allow(now) {
            tracing::error!(backend = drive_thread.backend_name(), suppressed, "drive stalled: not applying commands (systemd's watchdog, if any, will restart the agent)");
        }
        if status_linked != live.is_some() {
            status_linked = live.is_some();
            service.status(&format!("{} {}", if live.is_some() { "connected to" } else { "dialing" }, config.station));
        }
        // A timer at the session's next deadline (the watchdog and the command's
        // expiry exactly), or the drive's re-apply interval: no polling.
        // (No ping timer while the drive is stalled: the ping is withheld, not due.)
        let ping_at = service.next_ping_us().filter(|_| drive_keeping_up).unwrap_or(u64::MAX);
        let wake = session.next_wakeup_us(now).min(last_apply_us + drive_interval_us).min(ping_at);
        let dialing = async {
            match connecting.as_mut() {
                Some(f) => f.await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = &mut shutdown => break,
            _ = tokio::time::sleep_until(tokio::time::Instant::from_std(clock.instant_at(wake))) => {}
            r = frame_rx.changed() => {
                if r.is_err() {
                    // Source thread gone; its event says why.
                    result = source_gone(src_ev_rx.recv().await, &mut summary);
                    break;
                }
                let Some(c) = frame_rx.borrow_and_update().clone() else { continue };
                session.on_frame_captured(clock.now_us());
                // Frames the watch slot overwrote before we looked, and the one we replace now.
                // Sequences come from the source (a replayed file may hold anything): saturate.
                let gap = last_seq.map_or(0, |l| c.frame.sequence.saturating_sub(l.saturating_add(1)));
                session.on_frames_dropped(gap.saturating_add(pending.is_some() as u64));
                last_seq = Some(c.frame.sequence);
                pending = if live.is_some() { Some(c) } else { None };
            }
            ev = src_ev_rx.recv() => {
                result = source_gone(ev, &mut summary);
                break;
            }
            r = dialing => {
                connecting = None;
                let now = clock.now_us();
                match r {
                    Ok(d) => {
                        let reply = d.reply.clone();
                        match session.on_hello_reply(reply, now) {
                            Ok(codec) => {
                                generation += 1;
                                summary.connections += 1;
                                tracing::info!(station = %config.station, ?codec, "connected");
                                live = Some(start_live(d, generation, ev_tx.clone()));
                            }
                            Err(e) => {
                                summary.connect_failures += 1;
                                tracing::warn!(error = %e, "station refused the session");
                                d.conn.close(0u32.into(), b"refused");
                            }
                        }
                    }
                    Err(e) => {
                        summary.connect_failures += 1;
                        match e {
                            DialError::Unanswered(_) => session.on_dial_unanswered(now),
                            DialError::Failed(_) => session.on_link_lost(now),
                        }
                        // TLS refusals land here: say why, not at debug where nobody looks.
                        if let Some(suppressed) = connect_log.allow(now) {
                            tracing::warn!(station = %config.station, error = %e, suppressed, "connect failed");
                        }
                    }
                }
            }
            ev = ev_rx.recv() => {
                let Some((g, ev)) = ev else { continue };
                let now = clock.now_us();
                let Some(l) = live.as_mut().filter(|l| l.generation == g) else { continue };
                if matches!(ev, LinkEvent::Station(_)) {
                    session.on_station_activity(now);
                }
                match ev {
                    LinkEvent::Station(StationMessage::Steer(cmd)) => {
                        let seq = cmd.sequence;
                        match session.on_command(cmd, now) {
                            Ok(()) => {}
                            // Reordered datagrams: harmless, the newer command already applies.
                            Err(why @ CommandReject::NotNewer { .. }) => tracing::debug!(seq, %why, "command rejected"),
                            Err(why) => {
                                if let Some(suppressed) = reject_log.allow(now) {
                                    let hint = match why {
                                        CommandReject::ExpiryTooFar { .. } => "the station's command_ttl_ms exceeds this rover's max_command_ttl_ms, or the clock offset is wrong",
                                        CommandReject::Expired { .. } => "commands arrive after their expiry: link too slow, or the clock offset is wrong",
                                        CommandReject::BadTwist => "the station commands speeds beyond this rover's max_linear_mps / max_angular_radps",
                                        _ => "",
                                    };
                                    tracing::warn!(seq, %why, hint, suppressed, "command rejected: the rover does not drive on it");
                                }
                            }
                        }
                    }
                    LinkEvent::Station(StationMessage::FrameTiming(t)) => session.on_frame_timing(t, now),
                    LinkEvent::Station(StationMessage::Ping(p)) => l.send(&RoverMessage::Pong(answer_ping(p, now))),
                    LinkEvent::Station(StationMessage::Pong(p)) => {
                        if let Err(e) = session.on_pong(p, now) {
                            tracing::debug!(error = %e, "pong ignored");
                        }
                    }
                    LinkEvent::Station(StationMessage::HelloReply(_)) => tracing::warn!("unexpected HelloReply ignored"),
                    LinkEvent::Malformed(d) => tracing::warn!(detail = %d, "malformed message from station"),
                    LinkEvent::FrameDone { seq, ok } => {
                        if l.in_flight.take_if(|(s, _)| *s == seq).is_some() {
                            match ok {
                                Ok(as_datagrams) => {
                                    session.on_frame_sent(seq, now);
                                    summary.frames_as_datagrams += as_datagrams as u64;
                                }
                                Err(e) => {
                                    tracing::debug!(seq, error = %e, "frame send failed");
                                    session.on_frame_reset(seq, now);
                                }
                            }
                        }
                    }
                    LinkEvent::FrameExpired { seq } => {
                        tracing::debug!(seq, "frame not acknowledged by its deadline; reset");
                        session.on_frame_reset(seq, now);
                    }
                    LinkEvent::Closed(why) => {
                        tracing::warn!(%why, "link lost");
                        session.on_link_lost(now);
                        drop_live(&mut live, &mut pending, "lost");
                    }
                }
            }
        }
    }

    // Leave the rover stopped whatever ended the run: the stop is written
    // before anything else is torn down.
    service.stopping();
    session.on_link_lost(clock.now_us());
    let _ = tokio::task::spawn_blocking(move || drive_thread.stop_and_join()).await;
    stop_source.store(true, Ordering::Relaxed);
    if let Some(l) = live.take() {
        l.close("rover shutting down");
    }
    endpoint.close(0u32.into(), b"bye");
    let _ = tokio::time::timeout(Duration::from_millis(500), endpoint.wait_idle()).await;
    let stats = session.stats();
    summary.frames_captured = captured.load(Ordering::Relaxed);
    summary.frames_sent = stats.frames_sent;
    summary.frames_dropped = stats.frames_dropped;
    summary.frames_reset = stats.frames_reset;
    summary.commands_applied = stats.commands_applied;
    summary.commands_rejected = stats.commands_rejected;
    summary.final_level = session.level_index();
    summary.loss_estimate = session.loss_estimate();
    summary.last_latency = session.last_latency();
    result.map(|()| summary)
}
