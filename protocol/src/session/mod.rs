//! Sans-IO link session state machines, driven by an injected clock.
//!
//! The QUIC layers in `rover_agent::link` and `ground_station::link` own the
//! sockets; every decision about *what* to do lives here, as plain state
//! machines fed events and the current time (`now_us`, the caller's monotonic
//! clock). That keeps the safety logic (command ordering and expiry, the drive
//! watchdog, staleness) testable on a virtual clock, without sockets.
//!
//! - [`ClockSync`]: Ping/Pong clock-offset estimation (both sides).
//! - [`Backoff`]: capped exponential reconnect delays.
//! - [`RoverSession`]: handshake, command acceptance, the watchdog, frame
//!   pacing (latest frame wins, given up past the deadline) and degradation
//!   (from send times and the station's arrival reports).
//! - [`StationSession`]: handshake, frame admission, command issue/repeat,
//!   stale-frame stops.
//! - [`loss_tolerant`] (feature `quic`): a congestion-controller wrapper that
//!   does not take random radio loss for congestion.
//! - [`pki`] (feature `quic`): checks a pairing identity can work (chain,
//!   role, names, expiry, key) before any handshake is tried.

#[cfg(feature = "quic")]
pub mod loss_tolerant;
#[cfg(feature = "quic")]
pub mod pki;
#[cfg(feature = "quic")]
pub mod quic;

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::messages::{
    CloudFrame, CodecId, DriveState, FrameLatency, FrameTiming, Hello, HelloReply, LinkStats, Ping, Pong,
    SteerCommand, SteerReason, Telemetry, Twist, PROTOCOL_VERSION,
};

/// Errors a session reports: protocol violations and bad configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("peer speaks protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    Version { got: u16 },
    #[error("station rejected us: {0}")]
    Rejected(String),
    #[error("{0} arrived in the wrong state ({1})")]
    Unexpected(&'static str, &'static str),
    #[error("pong does not answer our ping: {0}")]
    BadPong(&'static str),
    #[error("bad hello: {0}")]
    BadHello(String),
}

// ---------------------------------------------------------------------------
// Clock offset

/// How many recent Ping/Pong samples the offset estimate is chosen from.
const CLOCK_WINDOW: usize = 16;
/// Timing reports the late-arrival check needs before it acts.
const ARRIVAL_MIN_SAMPLES: u32 = 3;
/// Step up only while frames arrive within this fraction of `late_arrival_ms`.
const ARRIVAL_RECOVER_FRACTION: f64 = 0.7;
/// Until this many samples are in, pings go 8× as often (at least 10 ms apart): the
/// first seconds of a connection need a good offset as much as the rest.
const CLOCK_WARMUP_SAMPLES: usize = 8;
/// Pongs with a longer round trip than this are ignored (queued behind a frame, useless).
const CLOCK_MAX_RTT_US: u64 = 2_000_000;

/// Estimates `peer_clock − local_clock` from Ping/Pong exchanges (NTP-style,
/// taking the minimum-RTT sample of a sliding window, which is the one least
/// disturbed by queueing).
#[derive(Debug, Clone)]
pub struct ClockSync {
    interval_us: u64,
    next_ping_us: u64,
    nonce: u64,
    outstanding: VecDeque<Ping>,
    samples: VecDeque<(u64, i64)>,
}

impl ClockSync {
    /// Pings every `interval_us` (8× as often until [`CLOCK_WARMUP_SAMPLES`]
    /// pongs are in), the first one at once.
    pub fn new(interval_us: u64, now_us: u64) -> Self {
        ClockSync { interval_us, next_ping_us: now_us, nonce: 0, outstanding: VecDeque::new(), samples: VecDeque::new() }
    }

    /// A ping to send now, if one is due.
    pub fn poll_ping(&mut self, now_us: u64) -> Option<Ping> {
        if now_us < self.next_ping_us {
            return None;
        }
        let interval = if self.samples.len() < CLOCK_WARMUP_SAMPLES { (self.interval_us / 8).max(10_000).min(self.interval_us) } else { self.interval_us };
        self.next_ping_us = now_us + interval;
        self.nonce += 1;
        let ping = Ping { nonce: self.nonce, sent_us: now_us };
        self.outstanding.push_back(ping);
        if self.outstanding.len() > CLOCK_WINDOW {
            self.outstanding.pop_front();
        }
        Some(ping)
    }

    /// When the next ping is due.
    pub fn next_ping_us(&self) -> u64 {
        self.next_ping_us
    }

    /// Takes in a pong; errors (and ignores it) if it answers no ping of ours.
    pub fn on_pong(&mut self, pong: Pong, now_us: u64) -> Result<(), SessionError> {
        let idx = self
            .outstanding
            .iter()
            .position(|p| p.nonce == pong.nonce && p.sent_us == pong.ping_sent_us)
            .ok_or(SessionError::BadPong("unknown nonce"))?;
        self.outstanding.remove(idx);
        if pong.ping_sent_us > now_us {
            return Err(SessionError::BadPong("sent in the future"));
        }
        let rtt = now_us - pong.ping_sent_us;
        if rtt > CLOCK_MAX_RTT_US {
            return Err(SessionError::BadPong("round trip too long to be useful"));
        }
        // i128: a hostile peer's reply_us may be anything; clamp rather than overflow.
        let offset = (pong.reply_us as i128 - (pong.ping_sent_us + rtt / 2) as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64;
        self.samples.push_back((rtt, offset));
        if self.samples.len() > CLOCK_WINDOW {
            self.samples.pop_front();
        }
        Ok(())
    }

    /// `peer_clock − local_clock` (µs), once a pong has arrived.
    pub fn offset_us(&self) -> Option<i64> {
        self.samples.iter().min_by_key(|s| s.0).map(|s| s.1)
    }

    /// Round trip of the best sample (µs).
    pub fn rtt_us(&self) -> Option<u64> {
        self.samples.iter().map(|s| s.0).min()
    }

    /// A local time expressed on the peer's clock.
    pub fn to_peer(&self, local_us: u64) -> Option<u64> {
        self.offset_us().map(|o| (local_us as i64).saturating_add(o).max(0) as u64)
    }

    /// A peer time expressed on the local clock.
    pub fn to_local(&self, peer_us: u64) -> Option<u64> {
        self.offset_us().map(|o| (peer_us as i64).saturating_sub(o).max(0) as u64)
    }

    /// Forgets everything (new connection: the peer may have restarted with a new clock).
    pub fn reset(&mut self, now_us: u64) {
        *self = ClockSync::new(self.interval_us, now_us);
    }
}

/// The answer to a peer's ping.
pub fn answer_ping(ping: Ping, now_us: u64) -> Pong {
    Pong { nonce: ping.nonce, ping_sent_us: ping.sent_us, reply_us: now_us }
}

// ---------------------------------------------------------------------------
// Backoff

/// Capped exponential backoff for reconnects (doubling from `min_us` to `max_us`).
#[derive(Debug, Clone)]
pub struct Backoff {
    min_us: u64,
    max_us: u64,
    next_us: u64,
}

impl Backoff {
    pub fn new(min_us: u64, max_us: u64) -> Self {
        Backoff { min_us, max_us, next_us: min_us }
    }
    /// The delay before the next attempt; each call doubles the following one, up to the cap.
    pub fn next_delay(&mut self) -> u64 {
        let d = self.next_us;
        self.next_us = (self.next_us.saturating_mul(2)).min(self.max_us);
        d
    }
    /// Back to the shortest delay (after a successful connection).
    pub fn reset(&mut self) {
        self.next_us = self.min_us;
    }
}

// ---------------------------------------------------------------------------
// Degradation

/// One rung of the degradation ladder: how frames are sent at that level.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DegradeLevel {
    /// Keep every n-th pixel in each direction (1 = full resolution).
    pub decimation: u32,
    /// Codec override; `None` keeps the one the station asked for.
    pub codec: Option<CodecId>,
    /// Frame-rate cap (frames per second).
    pub max_fps: f32,
}

/// When to step down (degrade) and back up the ladder, from measured send times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DegradePolicy {
    /// Levels from best (first) to most degraded (last).
    pub levels: Vec<DegradeLevel>,
    /// Degrade when the smoothed send time exceeds this fraction of the frame interval.
    pub overload_fraction: f32,
    /// Recover when it stays below this fraction for `recover_hold_ms`.
    pub recover_fraction: f32,
    /// Minimum time between two steps down (ms): lets the last step take effect.
    pub degrade_hold_ms: u64,
    /// How long the link must look healthy before stepping back up (ms).
    pub recover_hold_ms: u64,
    /// A step up that is undone within `recover_hold_ms` was a failed probe:
    /// the next hold doubles, up to this many times `recover_hold_ms`, so a
    /// link that cannot carry the better level is not re-probed every few
    /// seconds (each probe costs a few late frames). 1 disables the backoff.
    pub max_recover_backoff: u32,
    /// Degrade when frames reach the station later than this after capture
    /// (ms, smoothed, from the station's timing reports on the rover clock),
    /// and step up only while they arrive within 70 % of it. The end-to-end
    /// check behind the send-time one: a slow link can hide in buffers past
    /// the agent. 0 disables.
    pub late_arrival_ms: u64,
}

impl Default for DegradePolicy {
    fn default() -> Self {
        DegradePolicy {
            levels: vec![
                DegradeLevel { decimation: 1, codec: None, max_fps: 30.0 },
                DegradeLevel { decimation: 2, codec: None, max_fps: 30.0 },
                DegradeLevel { decimation: 2, codec: Some(CodecId::DepthSensorPrecision), max_fps: 30.0 },
                DegradeLevel { decimation: 2, codec: Some(CodecId::DepthSensorPrecision), max_fps: 10.0 },
                DegradeLevel { decimation: 4, codec: Some(CodecId::DepthSensorPrecision), max_fps: 5.0 },
            ],
            overload_fraction: 0.8,
            recover_fraction: 0.2,
            degrade_hold_ms: 500,
            recover_hold_ms: 3000,
            max_recover_backoff: 8,
            late_arrival_ms: 100,
        }
    }
}

impl DegradePolicy {
    pub fn validate(&self) -> Result<(), SessionError> {
        if self.levels.is_empty() {
            return Err(SessionError::Config("degrade.levels must not be empty".into()));
        }
        for (i, l) in self.levels.iter().enumerate() {
            if !(1..=16).contains(&l.decimation) {
                return Err(SessionError::Config(format!("degrade.levels[{i}].decimation must be 1..=16")));
            }
            if !(l.max_fps.is_finite() && l.max_fps > 0.0 && l.max_fps <= 1000.0) {
                return Err(SessionError::Config(format!("degrade.levels[{i}].max_fps must be in (0, 1000]")));
            }
        }
        in_range("degrade.late_arrival_ms", self.late_arrival_ms, 0, 10_000)?;
        if !(1..=64).contains(&self.max_recover_backoff) {
            return Err(SessionError::Config(format!("degrade.max_recover_backoff = {} must be in 1..=64", self.max_recover_backoff)));
        }
        let ok = |f: f32| f.is_finite() && f > 0.0 && f < 10.0;
        if !ok(self.overload_fraction) || !ok(self.recover_fraction) || self.recover_fraction >= self.overload_fraction {
            return Err(SessionError::Config(
                "degrade: need 0 < recover_fraction < overload_fraction < 10".into(),
            ));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Rover session

/// Timing and safety parameters of the rover's side of the link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoverSessionConfig {
    /// Stop the motors when no valid command arrived for this long (ms).
    pub command_timeout_ms: u64,
    /// Reject commands whose expiry lies further ahead than this (ms): guards
    /// against a wrong clock offset keeping a command alive.
    pub max_command_ttl_ms: u64,
    /// Stop when the camera delivered no frame for this long (ms).
    pub camera_stall_ms: u64,
    /// A frame not written into the transport within this long, or (on a
    /// stream) not fully acknowledged by the station within it, is given up
    /// (ms): it would be stale on arrival.
    pub frame_deadline_ms: u64,
    /// Clock-offset ping interval (ms).
    pub ping_interval_ms: u64,
    /// Telemetry interval (ms).
    pub telemetry_interval_ms: u64,
    /// Give up a connection whose handshake takes longer than this (ms).
    pub handshake_timeout_ms: u64,
    /// A connection that brought nothing from the station for this long (ms) is
    /// given up and redialed: the station sends commands at ≥ 20 Hz and pings,
    /// so this silence means it is gone. Without it a crashed station is noticed
    /// only at the idle timeout, and after quinn's probe backoff.
    pub link_silence_ms: u64,
    /// A dial attempt the station has not answered at all within this (ms) is
    /// given up and made afresh (the handshake may then take up to
    /// `handshake_timeout_ms`).
    pub dial_answer_ms: u64,
    /// First reconnect delay (ms); doubles per failure up to `reconnect_max_ms`.
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    /// Commands faster than this are refused as invalid (m/s), whatever the station says.
    pub max_linear_mps: f32,
    /// Turn rates above this are refused as invalid (rad/s).
    pub max_angular_radps: f32,
    /// Degradation ladder when the link cannot carry the frames.
    pub degrade: DegradePolicy,
}

impl Default for RoverSessionConfig {
    fn default() -> Self {
        RoverSessionConfig {
            command_timeout_ms: 250,
            max_command_ttl_ms: 1000,
            camera_stall_ms: 500,
            frame_deadline_ms: 250,
            ping_interval_ms: 250,
            telemetry_interval_ms: 200,
            handshake_timeout_ms: 2000,
            link_silence_ms: 1000,
            dial_answer_ms: 400,
            reconnect_min_ms: 100,
            reconnect_max_ms: 500,
            max_linear_mps: 2.0,
            max_angular_radps: 3.0,
            degrade: DegradePolicy::default(),
        }
    }
}

/// Checks one integer setting of a session config; the error names it and its range.
fn in_range(name: &str, v: u64, lo: u64, hi: u64) -> Result<(), SessionError> {
    if v < lo || v > hi {
        Err(SessionError::Config(format!("{name} = {v} must be in {lo}..={hi}")))
    } else {
        Ok(())
    }
}

impl RoverSessionConfig {
    pub fn validate(&self) -> Result<(), SessionError> {
        in_range("command_timeout_ms", self.command_timeout_ms, 20, 5000)?;
        in_range("max_command_ttl_ms", self.max_command_ttl_ms, self.command_timeout_ms, 10_000)?;
        in_range("camera_stall_ms", self.camera_stall_ms, 50, 60_000)?;
        in_range("frame_deadline_ms", self.frame_deadline_ms, 10, 10_000)?;
        in_range("ping_interval_ms", self.ping_interval_ms, 10, 10_000)?;
        in_range("telemetry_interval_ms", self.telemetry_interval_ms, 10, 60_000)?;
        in_range("handshake_timeout_ms", self.handshake_timeout_ms, 100, 60_000)?;
        in_range("link_silence_ms", self.link_silence_ms, 100, 60_000)?;
        in_range("dial_answer_ms", self.dial_answer_ms, 50, self.handshake_timeout_ms)?;
        in_range("reconnect_min_ms", self.reconnect_min_ms, 1, 60_000)?;
        in_range("reconnect_max_ms", self.reconnect_max_ms, self.reconnect_min_ms, 600_000)?;
        for (name, v) in [("max_linear_mps", self.max_linear_mps), ("max_angular_radps", self.max_angular_radps)] {
            if !(v.is_finite() && v > 0.0 && v <= 50.0) {
                return Err(SessionError::Config(format!("{name} = {v} must be in (0, 50]")));
            }
        }
        self.degrade.validate()
    }

    /// Valid values that are far from safe, in words (for `--check-config` and start-up logs).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        w.extend(command_timeout_warning(self.command_timeout_ms));
        if self.camera_stall_ms > 1000 {
            w.push(format!("camera_stall_ms = {}: the rover drives that long on a frozen camera (default 500)", self.camera_stall_ms));
        }
        if self.max_command_ttl_ms > 2000 {
            w.push(format!("max_command_ttl_ms = {}: commands stamped by a wrong clock offset live that long (default 1000)", self.max_command_ttl_ms));
        }
        if self.max_linear_mps > 3.0 {
            w.push(format!("max_linear_mps = {}: faster than a small rover can stop within its camera's range", self.max_linear_mps));
        }
        w
    }
}

/// Where the rover's connection stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoverLinkState {
    /// Waiting to reconnect at `retry_at_us`.
    Disconnected { retry_at_us: u64 },
    /// The I/O layer is dialing.
    Connecting { since_us: u64 },
    /// Hello sent, waiting for the reply.
    Handshaking { since_us: u64 },
    /// Accepted: frames flow, commands apply.
    Connected,
}

/// Why a command was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CommandReject {
    #[error("not connected")]
    NotConnected,
    #[error("sequence {got} is not newer than {last}")]
    NotNewer { got: u64, last: u64 },
    #[error("expired {late_us} µs ago")]
    Expired { late_us: u64 },
    #[error("expiry {ahead_us} µs ahead exceeds the maximum command lifetime")]
    ExpiryTooFar { ahead_us: u64 },
    #[error("twist is non-finite or beyond the rover's limits")]
    BadTwist,
    #[error("answers frame {0}, which was never sent")]
    UnknownFrame(u64),
}

/// What the motors should do now, and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveOutput {
    pub twist: Twist,
    pub state: DriveState,
    /// Sequence of the command being applied (None when stopped by the rover itself).
    pub command_sequence: Option<u64>,
    pub frame_sequence: Option<u64>,
    pub reason: Option<SteerReason>,
    /// When this output stops being valid on its own (rover clock, µs): the
    /// watchdog deadline or the command's expiry, whichever is first. A motor
    /// controller told this can stop by itself if the agent dies. None for stops.
    pub valid_until_us: Option<u64>,
}

/// Something the I/O layer must do about the frame in flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameAction {
    /// Give up this frame, it is past its deadline: reset its stream, or stop
    /// queueing its datagrams (shards already in the transport's buffer still go).
    Reset(u64),
}

#[derive(Debug, Clone, Copy)]
struct InFlight {
    sequence: u64,
    started_us: u64,
}

/// The rover's side of the link: accepts commands, runs the watchdog, paces frames.
#[derive(Debug, Clone)]
pub struct RoverSession {
    cfg: RoverSessionConfig,
    state: RoverLinkState,
    backoff: Backoff,
    clock: ClockSync,
    command_timeout_us: u64,
    station_codec: CodecId,
    last_sequence: Option<u64>,
    active: Option<(SteerCommand, u64)>,
    highest_frame_sent: Option<u64>,
    last_frame_at_us: Option<u64>,
    in_flight: Option<InFlight>,
    next_send_at_us: u64,
    level: usize,
    send_ewma_us: Option<f64>,
    /// Smoothed capture → received at the station (µs), from timing reports,
    /// and how many reports it holds since the last reset.
    arrival_ewma_us: Option<f64>,
    arrival_samples: u32,
    last_degrade_us: u64,
    healthy_since_us: Option<u64>,
    /// When the ladder last stepped up (a probe until it has held for a recover hold).
    last_recover_us: Option<u64>,
    /// Current multiplier of the recover hold (doubles per failed probe).
    recover_backoff: u32,
    last_reset_us: Option<u64>,
    source_interval_us: u64,
    /// Recent frames sent: (sequence, capture time, degradation level it was sent at).
    sent_captures: VecDeque<(u64, u64, usize)>,
    timings: VecDeque<FrameTiming>,
    latency_reported_for: Option<u64>,
    last_latency: Option<FrameLatency>,
    next_telemetry_us: u64,
    stats: LinkStats,
    /// When anything last arrived from the station on this connection.
    last_station_rx_us: u64,
    applied: Twist,
    drive_state: DriveState,
}

impl RoverSession {
    /// A session that will dial at once. `source_fps` is the camera's nominal
    /// rate (the frame interval the degradation policy compares send times with).
    pub fn new(cfg: RoverSessionConfig, source_fps: f32, now_us: u64) -> Result<Self, SessionError> {
        cfg.validate()?;
        let fps = if source_fps.is_finite() && source_fps > 0.0 { source_fps } else { 30.0 };
        Ok(RoverSession {
            backoff: Backoff::new(cfg.reconnect_min_ms * 1000, cfg.reconnect_max_ms * 1000),
            clock: ClockSync::new(cfg.ping_interval_ms * 1000, now_us),
            command_timeout_us: cfg.command_timeout_ms * 1000,
            cfg,
            state: RoverLinkState::Disconnected { retry_at_us: now_us },
            station_codec: CodecId::Raw16,
            last_sequence: None,
            active: None,
            highest_frame_sent: None,
            last_frame_at_us: None,
            in_flight: None,
            next_send_at_us: 0,
            level: 0,
            send_ewma_us: None,
            arrival_ewma_us: None,
            arrival_samples: 0,
            last_degrade_us: 0,
            healthy_since_us: None,
            last_recover_us: None,
            recover_backoff: 1,
            last_reset_us: None,
            source_interval_us: (1e6 / fps as f64) as u64,
            sent_captures: VecDeque::new(),
            timings: VecDeque::new(),
            latency_reported_for: None,
            last_latency: None,
            next_telemetry_us: now_us,
            stats: LinkStats::default(),
            last_station_rx_us: now_us,
            applied: Twist::STOP,
            drive_state: DriveState::WatchdogStop,
        })
    }

    pub fn state(&self) -> RoverLinkState {
        self.state
    }
    pub fn config(&self) -> &RoverSessionConfig {
        &self.cfg
    }
    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }
    pub fn stats(&self) -> LinkStats {
        let mut s = self.stats;
        s.rtt_us = self.clock.rtt_us().unwrap_or(0);
        s
    }
    pub fn last_latency(&self) -> Option<FrameLatency> {
        self.last_latency
    }
    /// The watchdog timeout in force (the smaller of ours and the station's).
    pub fn command_timeout_us(&self) -> u64 {
        self.command_timeout_us
    }

    /// True when the I/O layer should dial now (moves to `Connecting`).
    pub fn poll_connect(&mut self, now_us: u64) -> bool {
        match self.state {
            RoverLinkState::Disconnected { retry_at_us } if now_us >= retry_at_us => {
                self.state = RoverLinkState::Connecting { since_us: now_us };
                true
            }
            _ => false,
        }
    }

    /// When the I/O layer should next call in, at the latest (µs).
    pub fn next_wakeup_us(&self, now_us: u64) -> u64 {
        let mut t = now_us + 50_000;
        match self.state {
            RoverLinkState::Disconnected { retry_at_us } => t = t.min(retry_at_us),
            RoverLinkState::Connecting { since_us } | RoverLinkState::Handshaking { since_us } => {
                t = t.min(since_us + self.cfg.handshake_timeout_ms * 1000 + 1)
            }
            RoverLinkState::Connected => {}
        }
        // The stop deadlines are timers at the exact instant, not polls: the
        // watchdog (arrival + timeout), the command's own expiry, the camera stall.
        if let Some((c, at)) = &self.active {
            t = t.min(self.valid_until_us(c, *at));
        }
        if let Some(f) = self.last_frame_at_us {
            let stall_at = f + self.cfg.camera_stall_ms * 1000;
            if stall_at > now_us {
                t = t.min(stall_at + 1);
            }
        }
        if self.state == RoverLinkState::Connected {
            t = t.min(self.clock.next_ping_us()).min(self.next_telemetry_us);
            t = t.min(self.last_station_rx_us + self.cfg.link_silence_ms * 1000 + 1);
            if let Some(f) = self.in_flight {
                t = t.min(f.started_us + self.cfg.frame_deadline_ms * 1000);
            }
        }
        t.max(now_us)
    }

    /// The transport connected; returns the Hello to send (moves to `Handshaking`).
    pub fn on_connected(&mut self, hello: Hello, now_us: u64) -> Hello {
        self.state = RoverLinkState::Handshaking { since_us: now_us };
        self.clock.reset(now_us);
        // A new connection numbers its commands afresh.
        self.last_sequence = None;
        self.active = None;
        self.in_flight = None;
        self.sent_captures.clear();
        self.timings.clear();
        self.highest_frame_sent = None;
        // Arrival times measured on the old connection's clock offset mean nothing now.
        self.arrival_ewma_us = None;
        self.arrival_samples = 0;
        hello
    }

    /// The station answered our Hello. On success returns the codec it asked for.
    pub fn on_hello_reply(&mut self, reply: HelloReply, now_us: u64) -> Result<CodecId, SessionError> {
        if !matches!(self.state, RoverLinkState::Handshaking { .. }) {
            return Err(SessionError::Unexpected("HelloReply", "not handshaking"));
        }
        match reply {
            HelloReply::Accepted { protocol_version, codec, command_timeout_us, .. } => {
                if protocol_version != PROTOCOL_VERSION {
                    self.on_link_lost(now_us);
                    return Err(SessionError::Version { got: protocol_version });
                }
                // The stricter of the two timeouts wins; a zero from the station is ignored.
                let ours = self.cfg.command_timeout_ms * 1000;
                self.command_timeout_us = if command_timeout_us == 0 { ours } else { ours.min(command_timeout_us) };
                self.station_codec = codec;
                self.state = RoverLinkState::Connected;
                self.backoff.reset();
                self.last_station_rx_us = now_us;
                Ok(codec)
            }
            HelloReply::Rejected { reason } => {
                self.on_link_lost(now_us);
                Err(SessionError::Rejected(reason))
            }
        }
    }

    /// The connection failed or closed: stop at once and schedule a reconnect.
    pub fn on_link_lost(&mut self, now_us: u64) {
        let delay = self.backoff.next_delay();
        self.disconnect(now_us + delay);
    }

    /// Drops the connection's command and frame in flight; redial at `retry_at_us`.
    fn disconnect(&mut self, retry_at_us: u64) {
        self.state = RoverLinkState::Disconnected { retry_at_us };
        self.active = None;
        self.in_flight = None;
    }

    /// When the command that arrived at `arrived_us` stops being valid: the
    /// watchdog deadline or its own expiry, whichever is first.
    fn valid_until_us(&self, cmd: &SteerCommand, arrived_us: u64) -> u64 {
        (arrived_us + self.command_timeout_us).min(cmd.expires_rover_us)
    }

    /// A dial the station did not answer at all: redial after `reconnect_min_ms`
    /// without growing the backoff. The backoff spares a station that refuses
    /// us; an unanswered attempt costs it nothing, and redialing finds it as
    /// soon as it (or the radio) is back.
    pub fn on_dial_unanswered(&mut self, now_us: u64) {
        self.disconnect(now_us + self.cfg.reconnect_min_ms * 1000);
    }

    /// Something arrived from the station (any message on any carrier).
    pub fn on_station_activity(&mut self, now_us: u64) {
        self.last_station_rx_us = self.last_station_rx_us.max(now_us);
    }

    /// True if the connection brought nothing for `link_silence_ms`: the I/O
    /// layer must close it (the session already counts it as lost and stopped).
    pub fn poll_link_silence(&mut self, now_us: u64) -> bool {
        if self.state == RoverLinkState::Connected && now_us.saturating_sub(self.last_station_rx_us) > self.cfg.link_silence_ms * 1000 {
            self.on_link_lost(now_us);
            true
        } else {
            false
        }
    }

    /// True if the handshake has taken too long: the I/O layer should drop the connection
    /// (the session already counts it as lost).
    pub fn poll_handshake_timeout(&mut self, now_us: u64) -> bool {
        let since = match self.state {
            RoverLinkState::Connecting { since_us } | RoverLinkState::Handshaking { since_us } => since_us,
            _ => return false,
        };
        if now_us.saturating_sub(since) > self.cfg.handshake_timeout_ms * 1000 {
            self.on_link_lost(now_us);
            true
        } else {
            false
        }
    }

    /// A steering command arrived; it is applied only if newer, unexpired and sane.
    pub fn on_command(&mut self, cmd: SteerCommand, now_us: u64) -> Result<(), CommandReject> {
        let r = self.check_command(&cmd, now_us);
        match r {
            Ok(()) => {
                self.last_sequence = Some(cmd.sequence);
                self.active = Some((cmd, now_us));
            }
            Err(_) => self.stats.commands_rejected += 1,
        }
        r
    }

    fn check_command(&self, cmd: &SteerCommand, now_us: u64) -> Result<(), CommandReject> {
        if self.state != RoverLinkState::Connected {
            return Err(CommandReject::NotConnected);
        }
        if let Some(last) = self.last_sequence {
            if cmd.sequence <= last {
                return Err(CommandReject::NotNewer { got: cmd.sequence, last });
            }
        }
        if cmd.expires_rover_us <= now_us {
            return Err(CommandReject::Expired { late_us: now_us - cmd.expires_rover_us });
        }
        let ahead = cmd.expires_rover_us - now_us;
        if ahead > self.cfg.max_command_ttl_ms * 1000 {
            return Err(CommandReject::ExpiryTooFar { ahead_us: ahead });
        }
        let t = cmd.twist;
        if !(t.linear_mps.is_finite()
            && t.angular_radps.is_finite()
            && t.linear_mps.abs() <= self.cfg.max_linear_mps
            && t.angular_radps.abs() <= self.cfg.max_angular_radps)
        {
            return Err(CommandReject::BadTwist);
        }
        if self.highest_frame_sent.is_none_or(|h| cmd.frame_sequence > h) {
            return Err(CommandReject::UnknownFrame(cmd.frame_sequence));
        }
        Ok(())
    }

    /// The station's report on when it received and processed a frame.
    pub fn on_frame_timing(&mut self, timing: FrameTiming, now_us: u64) {
        // Only frames sent at the current level say anything about it (older
        // ones would push a level that was just left further down).
        if let Some(&(_, capture_us, _)) = self.sent_captures.iter().find(|(s, _, l)| *s == timing.frame_sequence && *l == self.level) {
            let age = timing.received_us.saturating_sub(capture_us) as f64;
            let e = self.arrival_ewma_us.map_or(age, |e| 0.7 * e + 0.3 * age);
            self.arrival_ewma_us = Some(e);
            self.arrival_samples = self.arrival_samples.saturating_add(1);
            let late = self.cfg.degrade.late_arrival_ms as f64 * 1000.0;
            // A few reports first: one alone may carry a rough early clock offset.
            if late > 0.0 && self.arrival_samples >= ARRIVAL_MIN_SAMPLES && e > late {
                self.degrade(now_us);
            }
        }
        // The command may have overtaken its timing report (datagram vs stream).
        if let Some(l) = self.last_latency.as_mut().filter(|l| l.frame_sequence == timing.frame_sequence && l.received_us == 0) {
            l.received_us = timing.received_us;
            l.processed_us = timing.processed_us;
        }
        self.timings.push_back(timing);
        if self.timings.len() > 16 {
            self.timings.pop_front();
        }
    }

    /// What the motors should do now. Call at least every few ms and whenever a
    /// command arrives; it also records latency the first time a frame's command applies.
    pub fn drive(&mut self, now_us: u64) -> DriveOutput {
        let stalled = self.last_frame_at_us.is_some_and(|t| now_us.saturating_sub(t) > self.cfg.camera_stall_ms * 1000);
        let valid = self.active.as_ref().filter(|(c, at)| now_us < self.valid_until_us(c, *at));
        let out = match (stalled, valid) {
            (true, _) => DriveOutput { twist: Twist::STOP, state: DriveState::CameraStall, command_sequence: None, frame_sequence: None, reason: None, valid_until_us: None },
            (false, None) => DriveOutput { twist: Twist::STOP, state: DriveState::WatchdogStop, command_sequence: None, frame_sequence: None, reason: None, valid_until_us: None },
            (false, Some((c, at))) => {
                let moving = matches!(c.reason, SteerReason::Clear | SteerReason::Obstacle);
                DriveOutput {
                    twist: c.twist,
                    state: if moving { DriveState::Driving } else { DriveState::CommandedStop },
                    command_sequence: Some(c.sequence),
                    frame_sequence: Some(c.frame_sequence),
                    reason: Some(c.reason),
                    valid_until_us: Some(self.valid_until_us(c, *at)),
                }
            }
        };
        if let (Some(seq), Some(fs)) = (out.command_sequence, out.frame_sequence) {
            if self.latency_reported_for != Some(seq) {
                self.latency_reported_for = Some(seq);
                self.stats.commands_applied += 1;
                self.record_latency(fs, seq, now_us);
            }
        }
        self.applied = out.twist;
        self.drive_state = out.state;
        out
    }

    fn record_latency(&mut self, frame_sequence: u64, _command_sequence: u64, now_us: u64) {
        if self.last_latency.is_some_and(|l| l.frame_sequence >= frame_sequence) {
            return; // already accounted (a repeat of the same decision)
        }
        let Some(&(_, capture_us, _)) = self.sent_captures.iter().find(|(s, _, _)| *s == frame_sequence) else { return };
        let timing = self.timings.iter().find(|t| t.frame_sequence == frame_sequence).copied().unwrap_or_default();
        let issued = self
            .active
            .as_ref()
            .and_then(|(c, _)| self.clock.to_local(c.issued_us))
            .unwrap_or(0);
        self.last_latency = Some(FrameLatency {
            frame_sequence,
            capture_us,
            received_us: timing.received_us,
            processed_us: timing.processed_us,
            command_issued_us: issued,
            command_applied_us: now_us,
        });
    }

    // --- frames ---

    /// The camera delivered a frame (resets the camera-stall timer).
    pub fn on_frame_captured(&mut self, now_us: u64) {
        self.last_frame_at_us = Some(now_us);
    }

    /// How frames should be encoded now (decimation, codec, rate cap).
    pub fn level(&self) -> DegradeLevel {
        let mut l = self.cfg.degrade.levels[self.level];
        l.codec = Some(l.codec.unwrap_or(self.station_codec));
        l
    }

    /// Index of the current degradation level (0 = best).
    pub fn level_index(&self) -> usize {
        self.level
    }

    /// True if the frame captured at `capture_us` may start now: connected,
    /// nothing in flight, and captured at least one rate-cap interval after
    /// the last frame sent. The cap is judged on capture times, so a late start
    /// never pushes later frames back, and a frame too early for the cap is
    /// never held (it would only age): the I/O layer keeps the newest frame in
    /// its slot, and whatever that replaces is dropped (see [`Self::on_frames_dropped`]).
    pub fn can_send_frame(&self, capture_us: u64) -> bool {
        self.state == RoverLinkState::Connected && self.in_flight.is_none() && capture_us >= self.next_send_at_us
    }

    /// A frame not yet sent was replaced by a newer one.
    pub fn on_frames_dropped(&mut self, n: u64) {
        self.stats.frames_dropped = self.stats.frames_dropped.saturating_add(n);
    }

    /// The I/O layer starts sending frame `sequence`, captured at `capture_us`.
    pub fn on_frame_send_started(&mut self, sequence: u64, capture_us: u64, now_us: u64) {
        self.in_flight = Some(InFlight { sequence, started_us: now_us });
        self.highest_frame_sent = Some(self.highest_frame_sent.map_or(sequence, |h| h.max(sequence)));
        self.sent_captures.push_back((sequence, capture_us, self.level));
        if self.sent_captures.len() > 32 {
            self.sent_captures.pop_front();
        }
        let interval = (1e6 / self.level().max_fps as f64) as u64;
        // Half a source interval of slack: capture stamps jitter, and a frame
        // a few ms "early" for the cap is still the one the cap means to let through.
        self.next_send_at_us = capture_us + interval.saturating_sub(self.source_interval_us / 2);
    }

    /// The frame in flight is past its deadline: the I/O layer must give it up ([`FrameAction::Reset`]).
    pub fn poll_frame_deadline(&mut self, now_us: u64) -> Option<FrameAction> {
        let f = self.in_flight?;
        (now_us.saturating_sub(f.started_us) > self.cfg.frame_deadline_ms * 1000).then_some(FrameAction::Reset(f.sequence))
    }

    /// The frame is fully written into the transport (the next one may start).
    pub fn on_frame_sent(&mut self, sequence: u64, now_us: u64) {
        let Some(f) = self.in_flight.filter(|f| f.sequence == sequence) else { return };
        self.in_flight = None;
        self.stats.frames_sent += 1;
        let d = now_us.saturating_sub(f.started_us) as f64;
        let ewma = match self.send_ewma_us {
            None => d,
            Some(e) => 0.7 * e + 0.3 * d,
        };
        self.send_ewma_us = Some(ewma);
        let interval = self.source_interval_us.max((1e6 / self.level().max_fps as f64) as u64) as f64;
        let p = &self.cfg.degrade;
        let hold_us = p.recover_hold_ms * 1000;
        // A step up that has held for a whole recover hold was a good probe.
        if self.last_recover_us.is_some_and(|t| now_us.saturating_sub(t) >= hold_us) {
            self.last_recover_us = None;
            self.recover_backoff = 1;
        }
        if ewma > p.overload_fraction as f64 * interval {
            self.degrade(now_us);
        } else if ewma < p.recover_fraction as f64 * interval && self.arrivals_on_time() {
            let since = *self.healthy_since_us.get_or_insert(now_us);
            if self.level > 0 && now_us.saturating_sub(since) >= hold_us * self.recover_backoff as u64 {
                self.level -= 1;
                self.send_ewma_us = None;
                self.healthy_since_us = None;
                self.last_recover_us = Some(now_us);
            }
        } else {
            self.healthy_since_us = None;
        }
    }

    /// A frame was reset (past its deadline) or its stream failed. Two within
    /// a second count as overload; one alone is a loss burst and is tolerated.
    pub fn on_frame_reset(&mut self, sequence: u64, now_us: u64) {
        if self.in_flight.is_some_and(|f| f.sequence == sequence) {
            self.in_flight = None;
        }
        self.stats.frames_reset += 1;
        if self.last_reset_us.is_some_and(|t| now_us.saturating_sub(t) < 1_000_000) {
            self.degrade(now_us);
        }
        self.last_reset_us = Some(now_us);
    }

    /// Frames reach the station in under [`ARRIVAL_RECOVER_FRACTION`] of
    /// `late_arrival_ms` (or nothing says otherwise): room for a better level's bigger frames.
    fn arrivals_on_time(&self) -> bool {
        let late = self.cfg.degrade.late_arrival_ms as f64 * 1000.0;
        late == 0.0 || self.arrival_ewma_us.is_none_or(|e| e < late * ARRIVAL_RECOVER_FRACTION)
    }

    fn degrade(&mut self, now_us: u64) {
        self.healthy_since_us = None;
        let hold = self.cfg.degrade.degrade_hold_ms * 1000;
        if self.level + 1 < self.cfg.degrade.levels.len() && now_us.saturating_sub(self.last_degrade_us) >= hold {
            self.level += 1;
            self.last_degrade_us = now_us;
            self.send_ewma_us = None;
            self.arrival_ewma_us = None;
            self.arrival_samples = 0;
            if self.last_recover_us.take().is_some() {
                // The probe failed: wait longer before the next one.
                self.recover_backoff = (self.recover_backoff * 2).min(self.cfg.degrade.max_recover_backoff);
            }
        }
    }

    // --- keep-alive, clock, telemetry ---

    /// A ping to send now (clock offset), when connected.
    pub fn poll_ping(&mut self, now_us: u64) -> Option<Ping> {
        (self.state == RoverLinkState::Connected || matches!(self.state, RoverLinkState::Handshaking { .. }))
            .then(|| self.clock.poll_ping(now_us))
            .flatten()
    }

    pub fn on_pong(&mut self, pong: Pong, now_us: u64) -> Result<(), SessionError> {
        self.clock.on_pong(pong, now_us)
    }

    /// Telemetry to send now, when connected.
    pub fn poll_telemetry(&mut self, now_us: u64) -> Option<Telemetry> {
        if self.state != RoverLinkState::Connected || now_us < self.next_telemetry_us {
            return None;
        }
        self.next_telemetry_us = now_us + self.cfg.telemetry_interval_ms * 1000;
        Some(Telemetry {
            time_us: now_us,
            drive_state: self.drive_state,
            applied: self.applied,
            battery_v: None,
            link: self.stats(),
            last_latency: self.last_latency,
        })
    }
}

// ---------------------------------------------------------------------------
// Station session

/// Timing parameters of the station's side of one rover connection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StationSessionConfig {
    /// Command repeat interval (ms); 50 ms = 20 Hz.
    pub command_interval_ms: u64,
    /// A fresh decision's command is repeated (with a new sequence) after this
    /// long rather than a whole interval: a lost datagram then costs this, not
    /// `command_interval_ms`. Not at once: QUIC would pack both copies into one
    /// packet, and lose them together.
    pub fresh_repeat_ms: u64,
    /// Lifetime of each command on the rover (ms), converted to the rover's clock.
    pub command_ttl_ms: u64,
    /// The rover's watchdog timeout we ask for (ms), sent in the HelloReply.
    pub command_timeout_ms: u64,
    /// The latest decision is repeated only while its frame arrived within this (ms).
    pub frame_fresh_ms: u64,
    /// After frames stop, send StaleFrame stops for this long (ms), then go quiet.
    pub stale_stop_ms: u64,
    /// A frame older than this on arrival (capture → now) is dropped unprocessed (ms).
    pub max_frame_age_ms: u64,
    /// Clock-offset ping interval (ms).
    pub ping_interval_ms: u64,
    /// Close a connection that sends more than this many malformed messages per second.
    pub max_malformed_per_s: u32,
    /// Codecs the station accepts, preferred first.
    pub codecs: Vec<CodecId>,
}

impl Default for StationSessionConfig {
    fn default() -> Self {
        StationSessionConfig {
            command_interval_ms: 50,
            fresh_repeat_ms: 10,
            command_ttl_ms: 300,
            command_timeout_ms: 250,
            frame_fresh_ms: 500,
            stale_stop_ms: 2000,
            max_frame_age_ms: 150,
            ping_interval_ms: 250,
            max_malformed_per_s: 50,
            codecs: vec![CodecId::DepthLossless, CodecId::DepthSensorPrecision, CodecId::Raw16],
        }
    }
}

impl StationSessionConfig {
    pub fn validate(&self) -> Result<(), SessionError> {
        // 20 Hz is the floor the rover's 250 ms watchdog is designed around.
        in_range("command_interval_ms", self.command_interval_ms, 5, 50)?;
        in_range("fresh_repeat_ms", self.fresh_repeat_ms, 1, self.command_interval_ms)?;
        // A rover refuses commands that live longer than its max_command_ttl_ms:
        // past the default one, every command would be refused.
        let rover_max = RoverSessionConfig::default().max_command_ttl_ms;
        if self.command_ttl_ms > rover_max {
            return Err(SessionError::Config(format!(
                "command_ttl_ms = {} exceeds {rover_max}, the rovers' default max_command_ttl_ms: they would refuse every command",
                self.command_ttl_ms
            )));
        }
        in_range("command_ttl_ms", self.command_ttl_ms, self.command_interval_ms, rover_max)?;
        in_range("command_timeout_ms", self.command_timeout_ms, 2 * self.command_interval_ms, 5000)?;
        in_range("frame_fresh_ms", self.frame_fresh_ms, 20, 10_000)?;
        in_range("stale_stop_ms", self.stale_stop_ms, 0, 60_000)?;
        in_range("max_frame_age_ms", self.max_frame_age_ms, 20, 60_000)?;
        in_range("ping_interval_ms", self.ping_interval_ms, 10, 10_000)?;
        if self.max_malformed_per_s == 0 {
            return Err(SessionError::Config("max_malformed_per_s must be > 0".into()));
        }
        if self.codecs.is_empty() {
            return Err(SessionError::Config("codecs must not be empty".into()));
        }
        if self.codecs.iter().all(|c| *c == CodecId::QuantizedPoints) {
            return Err(SessionError::Config(
                "codecs: rovers send depth frames (lossless, sensor-precision, raw16); quantized-points alone leaves no codec in common".into(),
            ));
        }
        Ok(())
    }

    /// Valid values that are far from safe, in words (for `--check-config` and start-up logs).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        w.extend(command_timeout_warning(self.command_timeout_ms));
        if self.max_frame_age_ms > 500 {
            w.push(format!("max_frame_age_ms = {}: steering on frames that old is steering blind (default 150)", self.max_frame_age_ms));
        }
        w
    }
}

/// Watchdog timeouts above this draw a warning: at 1 m/s that is half a metre driven blind.
pub const SAFE_COMMAND_TIMEOUT_MS: u64 = 500;

/// The warning for a watchdog timeout far from safe (either end's config may set it).
fn command_timeout_warning(ms: u64) -> Option<String> {
    (ms > SAFE_COMMAND_TIMEOUT_MS)
        .then(|| format!("command_timeout_ms = {ms}: a rover keeps driving that long on its last command after the link dies (default 250)"))
}

/// Whether a received frame should be processed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameVerdict {
    Process,
    /// Older than a frame already accepted.
    OutOfOrder { latest: u64 },
    /// Captured too long ago to act on.
    Stale { age_us: u64 },
    /// Frames before the handshake are not accepted.
    NotReady,
}

#[derive(Debug, Clone, Copy)]
struct Decided {
    frame_sequence: u64,
    twist: Twist,
    reason: SteerReason,
}

/// The station's side of one rover connection.
#[derive(Debug, Clone)]
pub struct StationSession {
    cfg: StationSessionConfig,
    hello: Option<Hello>,
    clock: ClockSync,
    next_sequence: u64,
    latest_accepted: Option<u64>,
    latest_frame_rx_us: Option<u64>,
    decision: Option<Decided>,
    next_command_us: u64,
    established_us: u64,
    malformed_window: (u64, u32),
}

impl StationSession {
    pub fn new(cfg: StationSessionConfig, now_us: u64) -> Result<Self, SessionError> {
        cfg.validate()?;
        Ok(StationSession {
            clock: ClockSync::new(cfg.ping_interval_ms * 1000, now_us),
            cfg,
            hello: None,
            next_sequence: 1,
            latest_accepted: None,
            latest_frame_rx_us: None,
            decision: None,
            next_command_us: now_us,
            established_us: now_us,
            malformed_window: (now_us, 0),
        })
    }

    pub fn hello(&self) -> Option<&Hello> {
        self.hello.as_ref()
    }
    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }

    /// Answers the rover's Hello. A rejected hello leaves the session unusable.
    pub fn on_hello(&mut self, hello: Hello, now_us: u64) -> HelloReply {
        let reject = |reason: String| HelloReply::Rejected { reason };
        if self.hello.is_some() {
            return reject("duplicate hello".into());
        }
        if hello.protocol_version != PROTOCOL_VERSION {
            return reject(format!("protocol version {} unsupported, station speaks {PROTOCOL_VERSION}", hello.protocol_version));
        }
        if let Err(e) = crate::messages::check_name(&hello.rover_id) {
            let shown: String = hello.rover_id.chars().take(64).collect();
            return reject(format!("rover_id {shown:?}: {e}"));
        }
        if let Err(e) = hello.intrinsics.validate() {
            // The error already names the intrinsics.
            return reject(e.to_string());
        }
        if let Err(e) = hello.extrinsics.validate() {
            return reject(format!("extrinsics: {e}"));
        }
        if !(hello.depth_unit_m.is_finite() && hello.depth_unit_m > 0.0) {
            return reject("depth_unit_m must be > 0".into());
        }
        let Some(codec) = self.cfg.codecs.iter().copied().find(|c| hello.codecs.contains(c)) else {
            return reject(format!("no common codec (station accepts {:?})", self.cfg.codecs));
        };
        self.hello = Some(hello);
        self.established_us = now_us;
        HelloReply::Accepted {
            protocol_version: PROTOCOL_VERSION,
            station_id: String::new(),
            codec,
            command_timeout_us: self.cfg.command_timeout_ms * 1000,
        }
    }

    /// Decides whether a received frame is processed (only the newest, only fresh ones).
    pub fn on_frame(&mut self, frame: &CloudFrame, now_us: u64) -> FrameVerdict {
        if self.hello.is_none() {
            return FrameVerdict::NotReady;
        }
        if let Some(latest) = self.latest_accepted {
            if frame.sequence <= latest {
                return FrameVerdict::OutOfOrder { latest };
            }
        }
        if let Some(age) = self.frame_age_us(frame.capture_us, now_us) {
            if age > self.cfg.max_frame_age_ms * 1000 {
                return FrameVerdict::Stale { age_us: age };
            }
        }
        self.latest_accepted = Some(frame.sequence);
        self.latest_frame_rx_us = Some(now_us);
        FrameVerdict::Process
    }

    /// Capture → now on the station clock, once the clock offset is known.
    pub fn frame_age_us(&self, capture_rover_us: u64, now_us: u64) -> Option<u64> {
        self.clock.to_local(capture_rover_us).map(|c| now_us.saturating_sub(c))
    }

    /// Just before processing: is this frame still the newest and fresh? (A newer
    /// one may have arrived while the processor was busy.)
    pub fn still_worth_processing(&self, frame_sequence: u64, capture_rover_us: u64, now_us: u64) -> bool {
        self.latest_accepted == Some(frame_sequence) && self.stale_after_us(capture_rover_us).is_none_or(|d| now_us <= d)
    }

    /// The local time after which a frame captured at `capture_rover_us` is
    /// older than `max_frame_age_ms` (None before the clock offset is known).
    pub fn stale_after_us(&self, capture_rover_us: u64) -> Option<u64> {
        self.clock.to_local(capture_rover_us).map(|c| c + self.cfg.max_frame_age_ms * 1000)
    }

    /// The processor decided on a frame: returns its timing report and the first
    /// command answering it (None if a newer frame's decision is already out or
    /// no clock offset is known yet).
    pub fn on_decision(
        &mut self,
        frame_sequence: u64,
        received_us: u64,
        twist: Twist,
        reason: SteerReason,
        obstacles: u32,
        now_us: u64,
    ) -> Option<(FrameTiming, SteerCommand)> {
        if self.decision.is_some_and(|d| d.frame_sequence >= frame_sequence) {
            return None;
        }
        self.decision = Some(Decided { frame_sequence, twist, reason });
        let timing = FrameTiming {
            frame_sequence,
            received_us: self.clock.to_peer(received_us)?,
            processed_us: self.clock.to_peer(now_us)?,
            obstacles,
        };
        let cmd = self.issue(frame_sequence, twist, reason, now_us)?;
        self.next_command_us = now_us + self.cfg.fresh_repeat_ms * 1000;
        Some((timing, cmd))
    }

    /// A timing report for a frame the station received but will not process
    /// (stale, superseded): the rover's late-arrival check must see those too,
    /// or frames later than `max_frame_age_ms` would go unreported.
    pub fn arrival_report(&self, frame_sequence: u64, received_us: u64) -> Option<FrameTiming> {
        Some(FrameTiming { frame_sequence, received_us: self.clock.to_peer(received_us)?, processed_us: 0, obstacles: 0 })
    }

    fn issue(&mut self, frame_sequence: u64, twist: Twist, reason: SteerReason, now_us: u64) -> Option<SteerCommand> {
        let expires_rover_us = self.clock.to_peer(now_us + self.cfg.command_ttl_ms * 1000)?;
        let cmd = SteerCommand { sequence: self.next_sequence, frame_sequence, issued_us: now_us, expires_rover_us, twist, reason };
        self.next_sequence += 1;
        self.next_command_us = now_us + self.cfg.command_interval_ms * 1000;
        Some(cmd)
    }

    /// The command due now, if any: the latest decision repeated while its frame
    /// is fresh, StaleFrame stops for `stale_stop_ms` after frames stop, then nothing.
    pub fn poll_command(&mut self, now_us: u64) -> Option<SteerCommand> {
        if self.hello.is_none() || now_us < self.next_command_us {
            return None;
        }
        let last_rx = self.latest_frame_rx_us.unwrap_or(self.established_us);
        let since = now_us.saturating_sub(last_rx);
        let fresh = self.cfg.frame_fresh_ms * 1000;
        match self.decision {
            Some(d) if since <= fresh => self.issue(d.frame_sequence, d.twist, d.reason, now_us),
            _ if since <= fresh + self.cfg.stale_stop_ms * 1000 => {
                let fs = self.decision.map_or(self.latest_accepted.unwrap_or(0), |d| d.frame_sequence);
                // Before any frame was sent there is nothing to answer: a rover rejects
                // commands for frames it never sent, so stay quiet.
                self.latest_accepted?;
                self.issue(fs, Twist::STOP, SteerReason::StaleFrame, now_us)
            }
            _ => {
                self.next_command_us = now_us + self.cfg.command_interval_ms * 1000;
                None
            }
        }
    }

    /// When the next command is due.
    pub fn next_command_us(&self) -> u64 {
        self.next_command_us
    }

    pub fn poll_ping(&mut self, now_us: u64) -> Option<Ping> {
        self.clock.poll_ping(now_us)
    }

    pub fn on_pong(&mut self, pong: Pong, now_us: u64) -> Result<(), SessionError> {
        self.clock.on_pong(pong, now_us)
    }

    /// Counts a malformed message; true when the peer exceeded the allowance and
    /// the connection should be closed.
    pub fn on_malformed(&mut self, now_us: u64) -> bool {
        let (start, count) = &mut self.malformed_window;
        if now_us.saturating_sub(*start) > 1_000_000 {
            *start = now_us;
            *count = 0;
        }
        *count += 1;
        *count > self.cfg.max_malformed_per_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Extrinsics, Intrinsics};

    const MS: u64 = 1000;

    fn hello() -> Hello {
        Hello {
            protocol_version: PROTOCOL_VERSION,
            rover_id: "r1".into(),
            camera_model: "sim".into(),
            intrinsics: Intrinsics::from_fov(424, 240, 1.5, 1.0),
            extrinsics: Extrinsics::default(),
            depth_unit_m: 0.001,
            codecs: vec![CodecId::Raw16],
        }
    }

    fn accepted(timeout_us: u64) -> HelloReply {
        HelloReply::Accepted { protocol_version: PROTOCOL_VERSION, station_id: "s".into(), codec: CodecId::Raw16, command_timeout_us: timeout_us }
    }

    /// A rover session connected at t = 1 s with frame 0 sent.
    fn connected_rover() -> (RoverSession, u64) {
        let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 1_000 * MS).unwrap();
        let t = 1_000 * MS;
        assert!(r.poll_connect(t));
        r.on_connected(hello(), t);
        r.on_hello_reply(accepted(250 * MS), t).unwrap();
        r.on_frame_captured(t);
        r.on_frame_send_started(0, t, t);
        r.on_frame_sent(0, t + MS);
        (r, t)
    }

    fn cmd(seq: u64, expires: u64, linear: f32) -> SteerCommand {
        SteerCommand {
            sequence: seq,
            frame_sequence: 0,
            issued_us: 0,
            expires_rover_us: expires,
            twist: Twist { linear_mps: linear, angular_radps: 0.0 },
            reason: SteerReason::Clear,
        }
    }

    #[test]
    fn clock_offset_from_symmetric_exchange() {
        // Peer clock = local + 5 s; one-way delay 10 ms each way.
        let mut c = ClockSync::new(100 * MS, 0);
        let p = c.poll_ping(0).unwrap();
        assert!(c.poll_ping(10 * MS).is_none(), "second ping before the warm-up interval");
        let pong = answer_ping(p, 5_000_000 + 10 * MS);
        c.on_pong(pong, 20 * MS).unwrap();
        assert_eq!(c.offset_us(), Some(5_000_000));
        assert_eq!(c.to_peer(1_000), Some(5_001_000));
        assert_eq!(c.to_local(5_001_000), Some(1_000));
    }

    #[test]
    fn pings_come_fast_until_the_window_has_samples() {
        let mut c = ClockSync::new(200 * MS, 0);
        let mut now = 0;
        let mut times = vec![];
        while times.len() < CLOCK_WARMUP_SAMPLES + 3 {
            if let Some(p) = c.poll_ping(now) {
                times.push(now);
                c.on_pong(answer_ping(p, now + MS), now + 2 * MS).unwrap();
            }
            now += MS;
        }
        let gaps: Vec<u64> = times.windows(2).map(|w| (w[1] - w[0]) / MS).collect();
        // 25 ms apart while warming up, then the configured 200 ms.
        assert!(gaps[..CLOCK_WARMUP_SAMPLES - 1].iter().all(|&g| g == 25), "{gaps:?}");
        assert!(gaps[CLOCK_WARMUP_SAMPLES..].iter().all(|&g| g == 200), "{gaps:?}");
    }

    #[test]
    fn hostile_pong_times_do_not_overflow() {
        // A peer may put any reply time in a Pong that echoes our ping.
        for reply_us in [u64::MAX, 1 << 63, 0] {
            let mut c = ClockSync::new(100 * MS, 0);
            let p = c.poll_ping(10 * MS).unwrap();
            c.on_pong(answer_ping(p, reply_us), 20 * MS).unwrap();
            let o = c.offset_us().unwrap();
            assert!(c.to_local(reply_us).is_some() && c.to_peer(0).is_some(), "offset {o}");
        }
    }

    #[test]
    fn clock_prefers_min_rtt_and_rejects_foreign_pongs() {
        let mut c = ClockSync::new(100 * MS, 0);
        // Sample 1: asymmetric queueing (60 ms out, 0 back) gives a wrong offset with big RTT.
        let p1 = c.poll_ping(0).unwrap();
        c.on_pong(answer_ping(p1, 1_000_000 + 60 * MS), 60 * MS).unwrap();
        // Sample 2: symmetric 2 ms each way.
        let p2 = c.poll_ping(100 * MS).unwrap();
        c.on_pong(answer_ping(p2, 1_000_000 + 102 * MS), 104 * MS).unwrap();
        assert_eq!(c.offset_us(), Some(1_000_000));
        // A pong for a nonce we never sent, and a replay, are errors and change nothing.
        let bogus = Pong { nonce: 999, ping_sent_us: 0, reply_us: 0 };
        assert!(c.on_pong(bogus, 200 * MS).is_err());
        assert!(c.on_pong(answer_ping(p2, 0), 200 * MS).is_err(), "replayed pong accepted");
        assert_eq!(c.offset_us(), Some(1_000_000));
        // A pong after an absurd round trip is ignored.
        let p3 = c.poll_ping(300 * MS).unwrap();
        assert!(c.on_pong(answer_ping(p3, 0), 300 * MS + CLOCK_MAX_RTT_US + 1).is_err());
    }

    #[test]
    fn backoff_doubles_and_caps_and_resets() {
        let mut b = Backoff::new(100, 2000);
        let d: Vec<u64> = (0..7).map(|_| b.next_delay()).collect();
        assert_eq!(d, vec![100, 200, 400, 800, 1600, 2000, 2000]);
        b.reset();
        assert_eq!(b.next_delay(), 100);
    }

    #[test]
    fn commands_apply_only_in_order_and_unexpired() {
        let (mut r, t) = connected_rover();
        assert!(r.on_command(cmd(5, t + 200 * MS, 0.5), t).is_ok());
        assert_eq!(r.drive(t).twist.linear_mps, 0.5);
        // Older and duplicate sequences are refused and do not replace the active one.
        assert_eq!(r.on_command(cmd(4, t + 200 * MS, 0.1), t), Err(CommandReject::NotNewer { got: 4, last: 5 }));
        assert_eq!(r.on_command(cmd(5, t + 200 * MS, 0.1), t), Err(CommandReject::NotNewer { got: 5, last: 5 }));
        assert_eq!(r.drive(t).twist.linear_mps, 0.5);
        // Expired on arrival.
        assert!(matches!(r.on_command(cmd(6, t - 1, 0.2), t), Err(CommandReject::Expired { .. })));
        // Expiry absurdly far ahead (bad clock offset).
        assert!(matches!(r.on_command(cmd(7, t + 10_000 * MS, 0.2), t), Err(CommandReject::ExpiryTooFar { .. })));
        // Non-finite / over-limit twist.
        assert_eq!(r.on_command(cmd(8, t + 100 * MS, f32::NAN), t), Err(CommandReject::BadTwist));
        assert_eq!(r.on_command(cmd(9, t + 100 * MS, 100.0), t), Err(CommandReject::BadTwist));
        // A command for a frame never sent.
        let mut c = cmd(10, t + 100 * MS, 0.3);
        c.frame_sequence = 99;
        assert_eq!(r.on_command(c, t), Err(CommandReject::UnknownFrame(99)));
        // Newer and valid: applied, even after gaps in the sequence.
        assert!(r.on_command(cmd(20, t + 200 * MS, 0.7), t + 10 * MS).is_ok());
        assert_eq!(r.drive(t + 10 * MS).twist.linear_mps, 0.7);
        assert_eq!(r.stats().commands_rejected, 7);
    }

    #[test]
    fn command_expiry_stops_before_watchdog() {
        let (mut r, t) = connected_rover();
        r.on_command(cmd(1, t + 100 * MS, 0.5), t).unwrap();
        assert_eq!(r.drive(t + 99 * MS).state, DriveState::Driving);
        let out = r.drive(t + 100 * MS);
        assert_eq!((out.twist, out.state), (Twist::STOP, DriveState::WatchdogStop));
    }

    #[test]
    fn watchdog_trips_at_timeout_and_resumes_only_on_fresh_command() {
        let (mut r, t) = connected_rover();
        r.on_frame_captured(t + 200 * MS);
        r.on_command(cmd(1, t + 900 * MS, 0.5), t).unwrap();
        assert_eq!(r.drive(t + 249 * MS).state, DriveState::Driving);
        let out = r.drive(t + 250 * MS);
        assert_eq!((out.twist, out.state), (Twist::STOP, DriveState::WatchdogStop));
        // Still stopped later; a stale repeat of the same command cannot revive it.
        assert!(r.on_command(cmd(1, t + 900 * MS, 0.5), t + 300 * MS).is_err());
        assert_eq!(r.drive(t + 300 * MS).state, DriveState::WatchdogStop);
        r.on_command(cmd(2, t + 900 * MS, 0.4), t + 310 * MS).unwrap();
        assert_eq!(r.drive(t + 310 * MS).twist.linear_mps, 0.4);
    }

    #[test]
    fn stop_deadlines_are_wakeups_at_the_exact_instant() {
        let (mut r, t) = connected_rover();
        r.on_frame_captured(t);
        // Watchdog first (arrival + 250 ms, expiry later): the loop is woken exactly then.
        r.on_command(cmd(1, t + 900 * MS, 0.5), t).unwrap();
        let out = r.drive(t);
        assert_eq!(out.valid_until_us, Some(t + 250 * MS));
        let mut now = t;
        // Walk the loop as the I/O layer does: sleep until the wakeup, call drive.
        while r.drive(now).state == DriveState::Driving {
            r.on_frame_captured(now);
            now = r.next_wakeup_us(now).max(now + 1);
        }
        assert_eq!(now, t + 250 * MS, "stopped at {} µs, not at the watchdog deadline", now - t);
        // Expiry before the watchdog: that instant is the wakeup, and the validity.
        r.on_command(cmd(2, now + 120 * MS, 0.5), now).unwrap();
        assert_eq!(r.drive(now).valid_until_us, Some(now + 120 * MS));
        let mut w = now;
        while r.drive(w).state == DriveState::Driving {
            r.on_frame_captured(w);
            w = r.next_wakeup_us(w).max(w + 1);
        }
        assert_eq!(w, now + 120 * MS);
        // Stops carry no validity.
        assert_eq!(r.drive(w).valid_until_us, None);
    }

    #[test]
    fn a_silent_station_is_given_up_at_link_silence_and_not_before() {
        let (mut r, t) = connected_rover();
        r.on_command(cmd(1, t + 200 * MS, 0.5), t).unwrap();
        // Pings or commands keep it alive.
        r.on_station_activity(t + 900 * MS);
        assert!(!r.poll_link_silence(t + 1_900 * MS));
        assert_eq!(r.state(), RoverLinkState::Connected);
        // Then silence: a wakeup just past the limit, and the link is dropped there.
        let due = r.next_wakeup_us(t + 1_900 * MS);
        assert!(due <= t + 1_900 * MS + 1, "{}", due - t);
        assert!(r.poll_link_silence(t + 1_900 * MS + 1));
        assert!(matches!(r.state(), RoverLinkState::Disconnected { .. }));
        assert_eq!(r.drive(t + 1_900 * MS + 1).twist, Twist::STOP);
        assert!(!r.poll_link_silence(t + 5_000 * MS), "a lost link is not lost twice");
    }

    #[test]
    fn unanswered_dials_retry_at_the_minimum_delay_refusals_back_off() {
        let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
        let mut now = 0;
        for _ in 0..5 {
            assert!(r.poll_connect(now));
            r.on_dial_unanswered(now + 400 * MS);
            now += 400 * MS;
            assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 100 * MS });
            now += 100 * MS;
        }
        // A refusal still backs off from where the backoff stood (it was never grown above).
        assert!(r.poll_connect(now));
        r.on_link_lost(now);
        assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 100 * MS });
        assert!(r.poll_connect(now + 100 * MS));
        r.on_link_lost(now + 100 * MS);
        assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 300 * MS });
    }

    #[test]
    fn camera_stall_is_a_wakeup() {
        let (mut r, t) = connected_rover();
        r.on_frame_captured(t);
        r.on_command(cmd(1, t + 900 * MS, 0.5), t).unwrap();
        // With commands renewed, the next stop deadline is the stall (500 ms after the last frame).
        let mut now = t;
        let mut seq = 2;
        while r.drive(now).state == DriveState::Driving {
            now = r.next_wakeup_us(now).max(now + 1);
            if now < t + 480 * MS {
                r.on_command(cmd(seq, now + 200 * MS, 0.5), now).unwrap();
                seq += 1;
            }
        }
        assert_eq!(r.drive(now).state, DriveState::CameraStall);
        assert!(now <= t + 500 * MS + 1, "stall noticed {} µs late", now - t - 500 * MS);
    }

    #[test]
    fn station_timeout_tightens_but_never_loosens_the_watchdog() {
        let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
        r.poll_connect(0);
        r.on_connected(hello(), 0);
        r.on_hello_reply(accepted(5_000 * MS), 0).unwrap();
        assert_eq!(r.command_timeout_us(), 250 * MS);
        r.on_link_lost(0);
        r.poll_connect(1_000 * MS);
        r.on_connected(hello(), 1_000 * MS);
        r.on_hello_reply(accepted(100 * MS), 1_000 * MS).unwrap();
        assert_eq!(r.command_timeout_us(), 100 * MS);
    }

    #[test]
    fn camera_stall_stops_even_with_fresh_commands() {
        let (mut r, t) = connected_rover();
        r.on_command(cmd(1, t + 900 * MS, 0.5), t + 450 * MS).unwrap();
        assert_eq!(r.drive(t + 500 * MS).state, DriveState::Driving);
        assert_eq!(r.drive(t + 501 * MS).state, DriveState::CameraStall);
        r.on_frame_captured(t + 520 * MS);
        r.on_command(cmd(2, t + 900 * MS, 0.5), t + 520 * MS).unwrap();
        assert_eq!(r.drive(t + 520 * MS).state, DriveState::Driving);
    }

    #[test]
    fn stop_reasons_report_commanded_stop() {
        let (mut r, t) = connected_rover();
        let mut c = cmd(1, t + 100 * MS, 0.0);
        c.reason = SteerReason::StaleFrame;
        r.on_command(c, t).unwrap();
        assert_eq!(r.drive(t).state, DriveState::CommandedStop);
    }

    #[test]
    fn link_loss_stops_at_once_and_reconnects_with_backoff() {
        let (mut r, t) = connected_rover();
        r.on_command(cmd(1, t + 200 * MS, 0.5), t).unwrap();
        r.on_link_lost(t + 10 * MS);
        assert_eq!(r.drive(t + 10 * MS).twist, Twist::STOP);
        assert!(r.on_command(cmd(2, t + 200 * MS, 0.5), t + 11 * MS).is_err(), "command accepted while disconnected");
        // Reconnect attempts: 100 ms, then 200, 400, capped at 500 ms.
        let mut now = t + 10 * MS;
        let mut delays = vec![];
        for _ in 0..7 {
            let due = match r.state() {
                RoverLinkState::Disconnected { retry_at_us } => retry_at_us,
                s => panic!("{s:?}"),
            };
            assert!(!r.poll_connect(due - 1));
            assert!(r.poll_connect(due));
            delays.push((due - now) / MS);
            now = due;
            r.on_link_lost(now); // dial failed
        }
        assert_eq!(delays, vec![100, 200, 400, 500, 500, 500, 500]);
        // A successful handshake resets the backoff; sequence numbering restarts per connection.
        now += 2000 * MS;
        assert!(r.poll_connect(now));
        r.on_connected(hello(), now);
        r.on_hello_reply(accepted(250 * MS), now).unwrap();
        r.on_frame_captured(now);
        r.on_frame_send_started(0, now, now);
        assert!(r.on_command(cmd(1, now + 200 * MS, 0.3), now).is_ok(), "sequence 1 refused on a new connection");
        r.on_link_lost(now);
        assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 100 * MS });
    }

    #[test]
    fn rejected_or_wrong_version_hello_disconnects() {
        let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
        r.poll_connect(0);
        r.on_connected(hello(), 0);
        assert!(matches!(r.on_hello_reply(HelloReply::Rejected { reason: "x".into() }, 0), Err(SessionError::Rejected(_))));
        assert!(matches!(r.state(), RoverLinkState::Disconnected { .. }));
        r.poll_connect(100 * MS);
        r.on_connected(hello(), 100 * MS);
        let bad = HelloReply::Accepted { protocol_version: 99, station_id: String::new(), codec: CodecId::Raw16, command_timeout_us: 0 };
        assert!(matches!(r.on_hello_reply(bad, 100 * MS), Err(SessionError::Version { got: 99 })));
        // A reply out of the blue is a protocol error.
        assert!(r.on_hello_reply(accepted(0), 100 * MS).is_err());
    }

    #[test]
    fn handshake_timeout() {
        let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
        r.poll_connect(0);
        r.on_connected(hello(), 0);
        assert!(!r.poll_handshake_timeout(2000 * MS));
        assert!(r.poll_handshake_timeout(2001 * MS));
        assert!(matches!(r.state(), RoverLinkState::Disconnected { .. }));
    }

    #[test]
    fn frame_pacing_deadline_reset_and_degradation() {
        let (mut r, t) = connected_rover();
        assert_eq!(r.level_index(), 0);
        // Rate cap: after a send, the next frame must be captured ~one interval later.
        assert!(!r.can_send_frame(t + 2 * MS));
        let mut now = t + 40 * MS;
        assert!(r.can_send_frame(now));
        r.on_frame_send_started(1, now, now);
        assert!(!r.can_send_frame(now + 100 * MS), "second frame while one is in flight");
        assert_eq!(r.poll_frame_deadline(now + 250 * MS), None);
        assert_eq!(r.poll_frame_deadline(now + 251 * MS), Some(FrameAction::Reset(1)));
        r.on_frame_reset(1, now + 251 * MS);
        assert_eq!(r.level_index(), 0, "a single reset is tolerated");
        r.on_frame_send_started(2, now + 300 * MS, now + 300 * MS);
        r.on_frame_reset(2, now + 600 * MS);
        assert_eq!(r.level_index(), 1, "two resets within a second must degrade");
        assert_eq!(r.level().decimation, 2);
        // Slow sends (> 80 % of the 33 ms interval) degrade further, but only once per hold time.
        now += 700 * MS;
        for i in 3..6 {
            r.on_frame_send_started(i, now, now);
            now += 30 * MS;
            r.on_frame_sent(i, now);
        }
        assert_eq!(r.level_index(), 1, "degraded again within the hold time");
        now += 600 * MS;
        r.on_frame_send_started(6, now, now);
        now += 30 * MS;
        r.on_frame_sent(6, now);
        assert_eq!(r.level_index(), 2);
        assert_eq!(r.level().codec, Some(CodecId::DepthSensorPrecision));
        // Fast sends for the recover hold step back up one level at a time.
        for i in 7..200 {
            r.on_frame_send_started(i, now, now);
            now += 2 * MS;
            r.on_frame_sent(i, now);
            now += 31 * MS;
        }
        assert!(r.level_index() < 2, "never recovered");
        assert_eq!(r.stats().frames_reset, 2);
    }

    #[test]
    fn failed_probes_back_off_the_recovery() {
        let (mut r, t) = connected_rover();
        let mut now = t + 100 * MS;
        let mut seq = 1;
        // Sends frames every 33 ms taking `took` each, for `ms`; returns the level after.
        let mut run = |r: &mut RoverSession, now: &mut u64, took: u64, ms: u64| {
            let end = *now + ms * MS;
            while *now < end {
                r.on_frame_send_started(seq, *now, *now);
                r.on_frame_sent(seq, *now + took * MS);
                seq += 1;
                *now += 33 * MS;
            }
            r.level_index()
        };
        assert_eq!(run(&mut r, &mut now, 30, 200), 1, "slow sends must degrade");
        // Healthy for a recover hold (3 s): step up, a probe.
        assert_eq!(run(&mut r, &mut now, 2, 3100), 0);
        // The better level is too much: back down, and the probe counts as failed.
        assert_eq!(run(&mut r, &mut now, 30, 200), 1);
        // Now it takes twice the hold to try again.
        assert_eq!(run(&mut r, &mut now, 2, 4000), 1, "re-probed before the doubled hold");
        assert_eq!(run(&mut r, &mut now, 2, 2200), 0);
        // This probe holds for a whole recover hold: the backoff resets.
        assert_eq!(run(&mut r, &mut now, 2, 3100), 0);
        assert_eq!(run(&mut r, &mut now, 30, 600), 1);
        assert_eq!(run(&mut r, &mut now, 2, 3400), 0, "backoff not reset after a good probe");
    }

    #[test]
    fn late_arrivals_degrade_and_hold_back_recovery() {
        let (mut r, t) = connected_rover();
        let mut now = t + 100 * MS;
        let timing = |seq: u64, capture: u64, transit_ms: u64| FrameTiming {
            frame_sequence: seq,
            received_us: capture + transit_ms * MS,
            processed_us: capture + transit_ms * MS + MS,
            obstacles: 0,
        };
        // Frames `seqs`, 33 ms apart, each sent in 2 ms and reported `transit_ms` after capture.
        let mut run = |r: &mut RoverSession, seqs: std::ops::Range<u64>, transit_ms: u64| {
            for seq in seqs {
                r.on_frame_send_started(seq, now, now);
                r.on_frame_sent(seq, now + 2 * MS);
                r.on_frame_timing(timing(seq, now, transit_ms), now + (transit_ms + 5) * MS);
                now += 33 * MS;
            }
            r.level_index()
        };
        // Frames arriving 40 ms after capture: nothing to do.
        assert_eq!(run(&mut r, 1..20, 40), 0);
        // The sends stay fast but frames arrive 160 ms late (a queue past the agent): degrade.
        assert_eq!(run(&mut r, 20..26, 160), 1, "late frames did not degrade");
        // Fast sends for well over a recover hold, but arrivals at 80 ms (over 70 % of the limit): no step up.
        assert_eq!(run(&mut r, 26..150, 80), 1, "stepped up while frames arrived late");
        // Arrivals back to 30 ms: recovery after the hold.
        assert_eq!(run(&mut r, 150..260, 30), 0);
    }

    #[test]
    fn rate_cap_is_judged_on_capture_times() {
        let (mut r, t) = connected_rover();
        // 30 fps source under the 30 fps cap: frame 1, captured at t, starts 8 ms late.
        r.on_frame_send_started(1, t, t + 8 * MS);
        r.on_frame_sent(1, t + 10 * MS);
        // Frame 2, captured one interval after frame 1, may go at once (counting
        // from the late start would have held it until t + 38 ms), even if its
        // capture stamp jitters early by several ms.
        assert!(!r.can_send_frame(t + 10 * MS));
        assert!(r.can_send_frame(t + 27 * MS));
        assert!(r.can_send_frame(t + 34 * MS));
        // A 10 fps cap on the 30 fps source lets through every third frame, whenever it starts.
        let mut cfg = RoverSessionConfig::default();
        cfg.degrade.levels.truncate(1);
        cfg.degrade.levels[0].max_fps = 10.0;
        let mut r = RoverSession::new(cfg, 30.0, t).unwrap();
        assert!(r.poll_connect(t));
        r.on_connected(hello(), t);
        r.on_hello_reply(accepted(250 * MS), t).unwrap();
        let mut sent = vec![];
        for i in 0..90u64 {
            // Capture stamps jitter by up to 9 ms.
            let capture = t + i * 100 * MS / 3 + [3, 9, 0, 3, 6][i as usize % 5] * MS;
            if r.can_send_frame(capture) {
                // Sending starts a few ms after capture and takes a few more.
                r.on_frame_send_started(i, capture, capture + 3 * MS);
                r.on_frame_sent(i, capture + 9 * MS);
                sent.push(i);
            }
        }
        assert_eq!(sent.len(), 30, "10 fps cap over 3 s sent {sent:?}");
        assert!(sent.windows(2).all(|w| w[1] - w[0] == 3), "{sent:?}");
    }

    #[test]
    fn latency_accounted_on_one_clock() {
        let (mut r, t) = connected_rover();
        // Station clock = rover + 1 s.
        let p = r.poll_ping(t).unwrap();
        r.on_pong(answer_ping(p, t + 1_000_000 + 5 * MS), t + 10 * MS).unwrap();
        let mut c = cmd(1, t + 300 * MS, 0.5);
        c.issued_us = t + 1_000_000 + 41 * MS;
        r.on_command(c, t + 45 * MS).unwrap();
        r.drive(t + 46 * MS);
        // The timing report arrives after the command it belongs to.
        r.on_frame_timing(FrameTiming { frame_sequence: 0, received_us: t + 20 * MS, processed_us: t + 40 * MS, obstacles: 1 }, t + 47 * MS);
        let l = r.last_latency().unwrap();
        assert_eq!(
            (l.frame_sequence, l.capture_us, l.received_us, l.processed_us, l.command_issued_us, l.command_applied_us),
            (0, t, t + 20 * MS, t + 40 * MS, t + 41 * MS, t + 46 * MS)
        );
        let tel = r.poll_telemetry(t + 50 * MS).unwrap();
        assert_eq!(tel.last_latency, Some(l));
        assert_eq!(tel.link.commands_applied, 1);
    }

    fn station_ready(now: u64, offset: i64) -> StationSession {
        let mut s = StationSession::new(StationSessionConfig::default(), now).unwrap();
        assert!(matches!(s.on_hello(hello(), now), HelloReply::Accepted { codec: CodecId::Raw16, .. }));
        let p = s.poll_ping(now).unwrap();
        s.on_pong(answer_ping(p, (now as i64 + offset) as u64), now).unwrap();
        s
    }

    fn frame(seq: u64, capture: u64) -> CloudFrame {
        CloudFrame {
            sequence: seq,
            capture_us: capture,
            sent_us: capture,
            codec: CodecId::Raw16,
            width: 1,
            height: 1,
            intrinsics: Intrinsics::from_fov(1, 1, 1.0, 1.0),
            odometry: None,
            payload: vec![0, 0],
        }
    }

    #[test]
    fn station_rejects_bad_hellos() {
        let mut s = StationSession::new(StationSessionConfig::default(), 0).unwrap();
        let mut h = hello();
        h.protocol_version = PROTOCOL_VERSION + 1;
        assert!(matches!(s.on_hello(h, 0), HelloReply::Rejected { .. }));
        let mut h = hello();
        h.codecs = vec![CodecId::QuantizedPoints];
        assert!(matches!(s.on_hello(h, 0), HelloReply::Rejected { .. }));
        let mut h = hello();
        h.intrinsics.fx = f32::NAN;
        assert!(matches!(s.on_hello(h, 0), HelloReply::Rejected { .. }));
        assert!(s.hello().is_none());
        assert!(matches!(s.on_hello(hello(), 0), HelloReply::Accepted { .. }));
        assert!(matches!(s.on_hello(hello(), 0), HelloReply::Rejected { .. }), "duplicate hello accepted");
    }

    #[test]
    fn station_rejects_hello_with_bad_extrinsics() {
        let mut s = StationSession::new(StationSessionConfig::default(), 0).unwrap();
        let mut h = hello();
        h.extrinsics.pitch_rad = f32::NAN;
        match s.on_hello(h, 0) {
            HelloReply::Rejected { reason } => {
                assert!(reason.contains("extrinsics"), "{reason}");
                assert!(reason.contains("pitch_rad"), "{reason}");
            }
            other => panic!("NaN pitch accepted: {other:?}"),
        }
        let mut h = hello();
        h.extrinsics.height_m = 50.0;
        assert!(matches!(s.on_hello(h, 0), HelloReply::Rejected { reason } if reason.contains("height_m")));
        assert!(s.hello().is_none(), "a rejected hello must not be kept");
        assert!(matches!(s.on_hello(hello(), 0), HelloReply::Accepted { .. }));
    }

    #[test]
    fn station_admits_only_newest_fresh_frames() {
        let t = 10_000 * MS;
        let mut s = StationSession::new(StationSessionConfig::default(), t).unwrap();
        assert_eq!(s.on_frame(&frame(1, t), t), FrameVerdict::NotReady);
        let mut s = station_ready(t, -(5_000 * MS as i64)); // rover clock = station − 5 s
        let rover_now = t - 5_000 * MS;
        assert_eq!(s.on_frame(&frame(3, rover_now - 30 * MS), t), FrameVerdict::Process);
        assert_eq!(s.on_frame(&frame(2, rover_now), t), FrameVerdict::OutOfOrder { latest: 3 });
        assert_eq!(s.on_frame(&frame(3, rover_now), t), FrameVerdict::OutOfOrder { latest: 3 });
        assert_eq!(s.on_frame(&frame(4, rover_now - 1_500 * MS), t), FrameVerdict::Stale { age_us: 1_500 * MS });
        // The rover hears when the stale frame arrived, on its own clock.
        let r = s.arrival_report(4, t).unwrap();
        assert_eq!((r.frame_sequence, r.received_us, r.processed_us), (4, rover_now, 0));
        assert_eq!(s.on_frame(&frame(5, rover_now), t), FrameVerdict::Process);
        assert!(!s.still_worth_processing(3, rover_now, t), "superseded frame still processed");
        assert!(s.still_worth_processing(5, rover_now, t));
        assert!(!s.still_worth_processing(5, rover_now, t + 1_001 * MS), "frame went stale while queued");
    }

    #[test]
    fn station_repeats_at_rate_then_stale_stops_then_silence() {
        let t = 1_000 * MS;
        let offset = 3_000 * MS as i64;
        let mut s = station_ready(t, offset);
        // No frame yet: nothing to say.
        assert_eq!(s.poll_command(t), None);
        assert_eq!(s.on_frame(&frame(1, t + 3_000 * MS), t), FrameVerdict::Process);
        let tw = Twist { linear_mps: 0.4, angular_radps: 0.1 };
        let (timing, c1) = s.on_decision(1, t, tw, SteerReason::Clear, 2, t + 20 * MS).unwrap();
        assert_eq!(timing.processed_us, t + 20 * MS + 3_000 * MS);
        assert_eq!(c1.expires_rover_us, t + 320 * MS + 3_000 * MS);
        assert_eq!(c1.sequence, 1);
        // Repeated 10 ms later (a lost datagram costs 10 ms, not 50), then every
        // 50 ms, with fresh sequence and expiry while the frame is fresh (500 ms).
        let (mut seqs, mut times) = (vec![], vec![]);
        let mut now = t + 20 * MS;
        while now <= t + 500 * MS {
            if let Some(c) = s.poll_command(now) {
                assert_eq!((c.twist, c.reason, c.frame_sequence), (tw, SteerReason::Clear, 1));
                assert_eq!(c.expires_rover_us, (now as i64 + 300 * MS as i64 + offset) as u64);
                seqs.push(c.sequence);
                times.push((now - t) / MS);
            }
            now += MS;
        }
        assert_eq!(seqs, (2..=11).collect::<Vec<_>>());
        assert_eq!(times, (0..10).map(|i| 30 + 50 * i).collect::<Vec<_>>());
        // Frames stopped: StaleFrame stops until 500 + 2000 ms, then silence.
        let c = s.poll_command(t + 571 * MS).unwrap();
        assert_eq!((c.twist, c.reason), (Twist::STOP, SteerReason::StaleFrame));
        assert!(s.poll_command(t + 2_499 * MS).is_some());
        assert_eq!(s.poll_command(t + 2_560 * MS), None);
        // A decision for an older frame than the latest decided is ignored.
        assert!(s.on_decision(0, t, tw, SteerReason::Clear, 0, t + 2_600 * MS).is_none());
    }

    #[test]
    fn station_sends_nothing_without_clock_offset() {
        let t = 1_000 * MS;
        let mut s = StationSession::new(StationSessionConfig::default(), t).unwrap();
        s.on_hello(hello(), t);
        assert_eq!(s.on_frame(&frame(1, 0), t), FrameVerdict::Process);
        assert!(s.on_decision(1, t, Twist::STOP, SteerReason::Clear, 0, t).is_none());
        assert_eq!(s.poll_command(t + 100 * MS), None);
    }

    #[test]
    fn malformed_flood_closes_connection() {
        let mut s = StationSession::new(StationSessionConfig::default(), 0).unwrap();
        for i in 0..50 {
            assert!(!s.on_malformed(i * MS));
        }
        assert!(s.on_malformed(51 * MS));
        // A trickle spread over time is tolerated.
        let mut s = StationSession::new(StationSessionConfig::default(), 0).unwrap();
        for i in 0..200 {
            assert!(!s.on_malformed(i * 100 * MS));
        }
    }

    #[test]
    fn configs_validate() {
        RoverSessionConfig::default().validate().unwrap();
        StationSessionConfig::default().validate().unwrap();
        let mut c = RoverSessionConfig::default();
        c.command_timeout_ms = 0;
        assert!(matches!(c.validate(), Err(SessionError::Config(m)) if m.contains("command_timeout_ms")));
        let mut c = RoverSessionConfig::default();
        c.degrade.levels.clear();
        assert!(c.validate().is_err());
        let mut s = StationSessionConfig::default();
        s.command_interval_ms = 100; // below 20 Hz
        assert!(s.validate().is_err());
    }
}
