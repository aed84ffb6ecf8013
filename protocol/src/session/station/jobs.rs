//! Which frame the station's processor takes, and when: the newest admitted
//! frame waits in a one-frame slot (a newer one supersedes it), the processor
//! takes it only while it is still the newest and fresh, and every frame not
//! processed is reported with why. The I/O layer runs the processor on a
//! thread and reports back; it decides nothing.

use std::collections::VecDeque;
use std::fmt;

use super::{FrameVerdict, StationSession};
use crate::messages::{CloudFrame, FrameTiming, SteerCommand, SteerReason, Twist};

/// A frame for the processor, from [`StationSession::poll_job`].
#[derive(Debug, Clone)]
pub struct FrameJob {
    pub frame: CloudFrame,
    /// When it arrived (local clock, µs).
    pub received_us: u64,
    /// Capture → now, as the planner should assume (0 before the clock offset is known).
    pub latency_s: f32,
    /// The processor must not start it after this instant (it may start late
    /// on a busy host); None before the clock offset is known.
    pub stale_at_us: Option<u64>,
}

/// What the processor made of a [`FrameJob`].
#[derive(Debug, Clone, PartialEq)]
pub enum JobOutcome {
    Decided { twist: Twist, reason: SteerReason, obstacles: u32 },
    /// It started past the job's `stale_at_us` and did not run.
    NotStarted,
    /// The frame could not be processed (bad payload...).
    Failed(String),
}

/// A frame that was not processed.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub sequence: u64,
    pub why: SkipReason,
}

/// Why a frame was not processed.
#[derive(Debug, Clone, PartialEq)]
pub enum SkipReason {
    /// Not admitted at all ([`StationSession::on_frame`]).
    Refused(FrameVerdict),
    Superseded,
    StaleWhenFree,
    StaleWhenStarted,
    Failed(String),
}

impl fmt::Display for SkipReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SkipReason::Refused(v) => write!(f, "{v:?}"),
            SkipReason::Superseded => f.write_str("superseded by a newer frame"),
            SkipReason::StaleWhenFree => f.write_str("stale by the time the processor was free"),
            SkipReason::StaleWhenStarted => f.write_str("stale by the time the processor started"),
            SkipReason::Failed(e) => write!(f, "processing failed: {e}"),
        }
    }
}

/// The slot, the processor's state and the skips not yet polled.
#[derive(Debug, Clone, Default)]
pub(super) struct Jobs {
    slot: Option<(CloudFrame, u64)>,
    running: Option<u64>,
    skipped: VecDeque<Skipped>,
}

impl StationSession {
    /// A whole frame arrived at `received_us` (rebuilt from datagrams or read
    /// from a stream). Admitted frames wait for the processor; the rest are
    /// skipped. Returns the arrival report to send when it came too late:
    /// the rover's degradation ladder listens for those.
    pub fn offer_frame(&mut self, frame: CloudFrame, received_us: u64, now_us: u64) -> Option<FrameTiming> {
        let sequence = frame.sequence;
        match self.on_frame(&frame, now_us) {
            FrameVerdict::Process => {
                if let Some((old, _)) = self.jobs.slot.replace((frame, received_us)) {
                    self.jobs.skipped.push_back(Skipped { sequence: old.sequence, why: SkipReason::Superseded });
                }
                None
            }
            v => {
                self.jobs.skipped.push_back(Skipped { sequence, why: SkipReason::Refused(v) });
                matches!(v, FrameVerdict::Stale { .. }).then(|| self.arrival_report(sequence, received_us)).flatten()
            }
        }
    }

    /// The frame the processor should take now, if it is free and the slot's
    /// frame is still the newest and fresh (else that frame is skipped).
    pub fn poll_job(&mut self, now_us: u64) -> Option<FrameJob> {
        if self.jobs.running.is_some() {
            return None;
        }
        let (frame, received_us) = self.jobs.slot.take()?;
        if !self.still_worth_processing(frame.sequence, frame.capture_us, now_us) {
            self.jobs.skipped.push_back(Skipped { sequence: frame.sequence, why: SkipReason::StaleWhenFree });
            return None;
        }
        self.jobs.running = Some(frame.sequence);
        let latency_s = self.frame_age_us(frame.capture_us, now_us).map_or(0.0, |a| a as f32 / 1e6);
        let stale_at_us = self.stale_after_us(frame.capture_us);
        Some(FrameJob { frame, received_us, latency_s, stale_at_us })
    }

    /// The processor is busy with a job.
    pub fn job_running(&self) -> bool {
        self.jobs.running.is_some()
    }

    /// The processor finished the job for frame `sequence`: returns the timing
    /// report and the first command answering it, when there is one. A frame
    /// that failed is answered with a stop rather than an old decision repeated.
    pub fn on_job_done(&mut self, sequence: u64, received_us: u64, outcome: JobOutcome, now_us: u64) -> Option<(FrameTiming, SteerCommand)> {
        if self.jobs.running == Some(sequence) {
            self.jobs.running = None;
        }
        match outcome {
            JobOutcome::Decided { twist, reason, obstacles } => self.on_decision(sequence, received_us, twist, reason, obstacles, now_us),
            JobOutcome::NotStarted => {
                self.jobs.skipped.push_back(Skipped { sequence, why: SkipReason::StaleWhenStarted });
                None
            }
            JobOutcome::Failed(e) => {
                self.jobs.skipped.push_back(Skipped { sequence, why: SkipReason::Failed(e) });
                self.on_decision(sequence, received_us, Twist::STOP, SteerReason::NoGround, 0, now_us)
            }
        }
    }

    /// The next frame that was not processed, oldest first.
    pub fn poll_skipped(&mut self) -> Option<Skipped> {
        self.jobs.skipped.pop_front()
    }
}
