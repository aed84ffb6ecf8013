//! The rover's side of the link ([`RoverSession`]): handshake, command
//! acceptance, the watchdog, frame pacing (latest frame wins, given up past
//! the deadline) and degradation (from send times and the station's arrival
//! reports). Its configuration is in `config`; how each frame goes out
//! (codec, deadline, datagrams with recovery or a stream) in `frame_send`.

mod config;
mod frame_send;
#[cfg(test)]
mod tests;

pub use config::RoverSessionConfig;
pub use frame_send::{FrameCarriage, FrameCarrier, FrameSend, FrameTransport, PathInfo};

use std::collections::VecDeque;

use super::{Backoff, ClockSync, DegradeLevel, SessionError};
use crate::frame_fec::LossEstimate;
use crate::messages::{
    CodecId, DriveState, FrameLatency, FrameTiming, Hello, HelloReply, LinkStats, Ping, Pong, SteerCommand, SteerReason,
    Telemetry, Twist, PROTOCOL_VERSION,
};

/// Timing reports the late-arrival check needs before it acts.
const ARRIVAL_MIN_SAMPLES: u32 = 3;
/// Step up only while frames arrive within this fraction of `late_arrival_ms`.
const ARRIVAL_RECOVER_FRACTION: f64 = 0.7;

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
    carriage: FrameCarriage,
    /// Packet loss on this connection, for sizing recovery shards.
    loss: LossEstimate,
    /// The loss the last datagram frame's recovery was sized for.
    last_loss: Option<f64>,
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
            carriage: FrameCarriage::default(),
            loss: LossEstimate::default(),
            last_loss: None,
        })
    }

    /// How frames are to be carried (default: datagrams with the default recovery).
    pub fn with_carriage(mut self, carriage: FrameCarriage) -> Self {
        self.carriage = carriage;
        self
    }

    /// The packet loss the last datagram frame's recovery shards were sized for.
    pub fn loss_estimate(&self) -> Option<f64> {
        self.last_loss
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
        // Only deadlines still ahead: a passed one has already stopped the
        // drive, and asking to be woken at `now` again would spin the loop.
        if let Some(until) = self.active.as_ref().map(|(c, at)| self.valid_until_us(c, *at)).filter(|&u| u > now_us) {
            t = t.min(until);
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
                // poll_frame_deadline fires once the deadline has passed, not at it.
                t = t.min(f.started_us + self.cfg.frame_deadline_ms * 1000 + 1);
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
                // Packet counters start over on a new connection.
                self.loss = LossEstimate::default();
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
                // Giving way drives too when it backs off; standing is a commanded stop.
                let moving = matches!(c.reason, SteerReason::Clear | SteerReason::Obstacle)
                    || (c.reason == SteerReason::Yield && c.twist != Twist::STOP);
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

    /// Starts frame `sequence`, captured at `capture_us`, when
    /// [`can_send_frame`](Self::can_send_frame) said yes: decides its codec,
    /// decimation, deadline and carrier (datagrams with recovery sized from
    /// `path`'s loss, or a stream), and counts it in flight.
    pub fn start_frame(&mut self, sequence: u64, capture_us: u64, now_us: u64, path: PathInfo) -> FrameSend {
        let level = self.level();
        self.on_frame_send_started(sequence, capture_us, now_us);
        let carrier = self.carriage.choose(path, &mut self.loss);
        if let FrameCarrier::Datagrams { loss, .. } = carrier {
            self.last_loss = Some(loss);
        }
        FrameSend {
            sequence,
            codec: level.codec.unwrap_or(self.station_codec),
            decimation: level.decimation,
            deadline_us: capture_us.max(now_us) + self.cfg.frame_deadline_ms * 1000,
            carrier,
        }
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
            degradation_level: self.level.min(u8::MAX as usize) as u8,
        })
    }
}
