//! The station's side of one rover connection ([`StationSession`]):
//! handshake, frame admission, command issue/repeat, stale-frame stops; its
//! configuration ([`StationSessionConfig`]); and in `jobs`, which frame the
//! processor takes and when.

mod jobs;

pub use jobs::{FrameJob, JobOutcome, SkipReason, Skipped};

use serde::{Deserialize, Serialize};

use super::{command_timeout_warning, ClockSync, RoverSessionConfig, SessionError};
use crate::config::{in_range, ConfigError};
use crate::messages::{
    CloudFrame, CodecId, FrameTiming, Hello, HelloReply, Ping, Pong, SteerCommand, SteerReason, Twist, PROTOCOL_VERSION,
};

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
    /// The latest decision is repeated only while its frame arrived within this
    /// (ms); after that, StaleFrame stops while frames keep arriving undecided.
    pub frame_fresh_ms: u64,
    /// After frames stop (or the decision goes stale), send StaleFrame stops
    /// for this long (ms), then go quiet.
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
    /// Checks every value; keys are relative to the `session` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        // 20 Hz is the floor the rover's 250 ms watchdog is designed around.
        in_range("command_interval_ms", self.command_interval_ms, 5, 50)?;
        in_range("fresh_repeat_ms", self.fresh_repeat_ms, 1, self.command_interval_ms)?;
        // A rover refuses commands that live longer than its max_command_ttl_ms:
        // past the default one, every command would be refused.
        let rover_max = RoverSessionConfig::default().max_command_ttl_ms;
        if self.command_ttl_ms > rover_max {
            return Err(ConfigError::new(
                "command_ttl_ms",
                format!("{} exceeds {rover_max}, the rovers' default max_command_ttl_ms: they would refuse every command", self.command_ttl_ms),
            ));
        }
        in_range("command_ttl_ms", self.command_ttl_ms, self.command_interval_ms, rover_max)?;
        in_range("command_timeout_ms", self.command_timeout_ms, 2 * self.command_interval_ms, 5000)?;
        in_range("frame_fresh_ms", self.frame_fresh_ms, 20, 10_000)?;
        in_range("stale_stop_ms", self.stale_stop_ms, 0, 60_000)?;
        in_range("max_frame_age_ms", self.max_frame_age_ms, 20, 60_000)?;
        in_range("ping_interval_ms", self.ping_interval_ms, 10, 10_000)?;
        if self.max_malformed_per_s == 0 {
            return Err(ConfigError::new("max_malformed_per_s", "must be > 0"));
        }
        if self.codecs.is_empty() {
            return Err(ConfigError::new("codecs", "must not be empty"));
        }
        if self.codecs.iter().all(|c| *c == CodecId::QuantizedPoints) {
            return Err(ConfigError::new(
                "codecs",
                "rovers send depth frames (lossless, sensor-precision, raw16); quantized-points alone leaves no codec in common",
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
    /// When that frame arrived (local clock): a decision is repeated only
    /// while it is fresh, however many newer frames arrive undecided.
    received_us: u64,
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
    jobs: jobs::Jobs,
    /// The operator's stop, held until released: it overrides every decision.
    operator_stop: bool,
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
            jobs: jobs::Jobs::default(),
            operator_stop: false,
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
        self.decision = Some(Decided { frame_sequence, received_us, twist, reason });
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

    /// Holds (or releases) an operator stop. While held, every command is an
    /// `OperatorStop` stop, whatever the processor decides, and stops keep
    /// going out while the connection lasts (frames or not): the rover stays
    /// stopped even if frames stop and resume. Holding sends the first stop at
    /// once; releasing lets the next fresh decision drive again.
    pub fn set_operator_stop(&mut self, stop: bool, now_us: u64) {
        if stop && !self.operator_stop {
            self.next_command_us = now_us;
        }
        self.operator_stop = stop;
    }

    /// Whether an operator stop is held.
    pub fn operator_stop(&self) -> bool {
        self.operator_stop
    }

    fn issue(&mut self, frame_sequence: u64, twist: Twist, reason: SteerReason, now_us: u64) -> Option<SteerCommand> {
        let (twist, reason) = if self.operator_stop { (Twist::STOP, SteerReason::OperatorStop) } else { (twist, reason) };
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
        let cmd = match self.decision {
            // Held until released, with or without frames or decisions.
            _ if self.operator_stop => self.issue(self.decision.map_or(0, |d| d.frame_sequence), Twist::STOP, SteerReason::OperatorStop, now_us),
            // Measured from the decided frame, not the newest one received: a hung
            // processor must not have its last decision repeated while frames arrive.
            Some(d) if now_us.saturating_sub(d.received_us) <= fresh => self.issue(d.frame_sequence, d.twist, d.reason, now_us),
            // A decision gone stale is withdrawn with explicit stops. Before the
            // first decision the rover is stopped already, and a stop would
            // claim to answer a frame nobody has looked at: stay quiet.
            Some(d) if since <= fresh + self.cfg.stale_stop_ms * 1000 => self.issue(d.frame_sequence, Twist::STOP, SteerReason::StaleFrame, now_us),
            _ => None,
        };
        if cmd.is_none() {
            // Nothing to send (or no clock offset yet): look again an interval later, not at once.
            self.next_command_us = now_us + self.cfg.command_interval_ms * 1000;
        }
        cmd
    }

    /// When the next command is due.
    pub fn next_command_us(&self) -> u64 {
        self.next_command_us
    }

    /// When [`poll_command`](Self::poll_command) or [`poll_ping`](Self::poll_ping)
    /// next has something (at least 1 ms from `now_us`: the loop's timer granularity).
    pub fn next_wakeup_us(&self, now_us: u64) -> u64 {
        self.next_command_us.min(self.clock.next_ping_us()).max(now_us + 1000)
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
    use crate::camera::Intrinsics;
    use crate::session::answer_ping;
    use crate::session::tests::{hello, MS};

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
            source_us: capture,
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
    fn the_processor_takes_only_the_newest_fresh_frame_and_every_other_is_reported() {
        let t = 10_000 * MS;
        let mut s = station_ready(t, 0);
        let skipped = |s: &mut StationSession| std::iter::from_fn(|| s.poll_skipped()).collect::<Vec<_>>();
        assert!(s.poll_job(t).is_none(), "nothing offered yet");
        // Two frames while the processor is free: the newer supersedes the older in the slot.
        assert!(s.offer_frame(frame(1, t - 20 * MS), t, t).is_none());
        assert!(s.offer_frame(frame(2, t - 10 * MS), t, t).is_none());
        assert_eq!(skipped(&mut s), [Skipped { sequence: 1, why: SkipReason::Superseded }]);
        // Nothing decided yet: no command claims to answer these frames.
        assert!(s.poll_command(t).is_none() && s.next_wakeup_us(t) > t);
        let job = s.poll_job(t).expect("frame 2 is fresh");
        assert_eq!(job.frame.sequence, 2);
        assert!((job.latency_s - 0.010).abs() < 1e-6, "{}", job.latency_s);
        assert_eq!(job.stale_at_us, Some(t - 10 * MS + s.cfg.max_frame_age_ms * 1000));
        // Busy: frame 3 waits; an old frame is refused and reported late to the rover.
        assert!(s.offer_frame(frame(3, t), t + 5 * MS, t + 5 * MS).is_none());
        assert!(s.poll_job(t + 5 * MS).is_none() && s.job_running());
        let late = s.offer_frame(frame(9, t - 2_000 * MS), t + 5 * MS, t + 5 * MS).expect("a stale frame is reported");
        assert_eq!(late.frame_sequence, 9);
        assert!(matches!(skipped(&mut s)[..], [Skipped { sequence: 9, why: SkipReason::Refused(FrameVerdict::Stale { .. }) }]));
        // The decision on 2 goes out with its timing; 3 is next.
        let twist = Twist { linear_mps: 0.4, angular_radps: 0.0 };
        let (timing, cmd) = s.on_job_done(2, t, JobOutcome::Decided { twist, reason: SteerReason::Clear, obstacles: 1 }, t + 30 * MS).unwrap();
        assert_eq!((timing.frame_sequence, cmd.frame_sequence, cmd.twist), (2, 2, twist));
        assert_eq!(s.poll_job(t + 30 * MS).unwrap().frame.sequence, 3);
        // A frame that fails is answered with a stop, not the old decision.
        let (_, stop) = s.on_job_done(3, t + 5 * MS, JobOutcome::Failed("bad payload".into()), t + 40 * MS).unwrap();
        assert_eq!((stop.frame_sequence, stop.twist), (3, Twist::STOP));
        assert_eq!(skipped(&mut s), [Skipped { sequence: 3, why: SkipReason::Failed("bad payload".into()) }]);
        // A frame that went stale in the slot, or before the processor started, is skipped.
        s.offer_frame(frame(10, t + 40 * MS), t + 41 * MS, t + 41 * MS);
        assert!(s.poll_job(t + 2_000 * MS).is_none());
        assert_eq!(skipped(&mut s), [Skipped { sequence: 10, why: SkipReason::StaleWhenFree }]);
        s.offer_frame(frame(11, t + 2_000 * MS), t + 2_000 * MS, t + 2_000 * MS);
        assert!(s.poll_job(t + 2_000 * MS).is_some());
        assert!(s.on_job_done(11, t + 2_000 * MS, JobOutcome::NotStarted, t + 3_000 * MS).is_none());
        assert_eq!(skipped(&mut s), [Skipped { sequence: 11, why: SkipReason::StaleWhenStarted }]);
        assert!(!s.job_running());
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
    fn an_operator_stop_overrides_every_decision_until_released() {
        let t = 1_000 * MS;
        let mut s = station_ready(t, 0);
        let tw = Twist { linear_mps: 0.4, angular_radps: 0.1 };
        assert_eq!(s.on_frame(&frame(1, t), t), FrameVerdict::Process);
        let (_, c) = s.on_decision(1, t, tw, SteerReason::Clear, 0, t).unwrap();
        assert_eq!(c.twist, tw);
        // Held: a stop goes out at once, not at the next repeat.
        s.set_operator_stop(true, t + 5 * MS);
        assert!(s.operator_stop());
        assert_eq!(s.next_wakeup_us(t + 5 * MS), t + 6 * MS, "the stop waits for the loop's next tick only");
        let c = s.poll_command(t + 5 * MS).expect("the stop is sent at once");
        assert_eq!((c.twist, c.reason), (Twist::STOP, SteerReason::OperatorStop));
        // A fresh decision to drive is answered with a stop too.
        assert_eq!(s.on_frame(&frame(2, t + 30 * MS), t + 30 * MS), FrameVerdict::Process);
        let (timing, c) = s.on_decision(2, t + 30 * MS, tw, SteerReason::Clear, 0, t + 40 * MS).unwrap();
        assert_eq!(timing.frame_sequence, 2);
        assert_eq!((c.twist, c.reason, c.frame_sequence), (Twist::STOP, SteerReason::OperatorStop, 2));
        // Long after frames stopped (past the stale stops' silence), stops still go out.
        let mut last = None;
        let mut now = t + 40 * MS;
        while now <= t + 10_000 * MS {
            if let Some(c) = s.poll_command(now) {
                assert_eq!((c.twist, c.reason), (Twist::STOP, SteerReason::OperatorStop));
                last = Some(now);
            }
            now += MS;
        }
        assert!(last.is_some_and(|l| l > t + 9_900 * MS), "stops stopped at {last:?}");
        // Released: the next fresh decision drives again.
        s.set_operator_stop(false, now);
        assert_eq!(s.on_frame(&frame(3, now), now), FrameVerdict::Process);
        let (_, c) = s.on_decision(3, now, tw, SteerReason::Clear, 0, now).unwrap();
        assert_eq!((c.twist, c.reason), (tw, SteerReason::Clear));
    }

    #[test]
    fn an_operator_stop_before_any_frame_is_sent_once_the_clock_is_known() {
        let t = 1_000 * MS;
        let mut s = StationSession::new(StationSessionConfig::default(), t).unwrap();
        s.on_hello(hello(), t);
        s.set_operator_stop(true, t);
        // No clock offset: no command can carry a valid expiry on the rover's clock.
        assert_eq!(s.poll_command(t), None);
        let p = s.poll_ping(t).unwrap();
        s.on_pong(answer_ping(p, t), t).unwrap();
        let c = s.poll_command(t + 50 * MS).expect("stop once the clock is known");
        assert_eq!((c.twist, c.reason, c.frame_sequence), (Twist::STOP, SteerReason::OperatorStop, 0));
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
}
