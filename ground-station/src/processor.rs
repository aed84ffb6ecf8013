//! Per-frame processing at the station: a received frame in, a steering
//! decision out. The link server owns one processor per connected rover and
//! runs it off the async runtime (it is CPU-bound).

use std::sync::Arc;

use protocol::messages::{CloudFrame, Hello, SteerReason, Twist};

use crate::view::FrameView;

/// What the server knows about a frame besides its contents.
#[derive(Debug, Clone)]
pub struct FrameContext {
    /// The rover's Hello (camera model, intrinsics, extrinsics, depth unit).
    pub hello: Hello,
    /// Estimated capture → now latency of this frame (s), from the clock offset;
    /// the planner limits speed so the rover can stop within what it sees.
    pub latency_s: f32,
}

/// The processor's answer for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub twist: Twist,
    pub reason: SteerReason,
    /// Obstacles found (for logs and telemetry).
    pub obstacles: usize,
    /// Milliseconds spent in decode + pipeline + planner.
    pub processing_ms: f32,
    /// What the processor saw and decided, to show (dashboard, Foxglove, MCAP);
    /// None from processors that keep nothing to show.
    pub view: Option<Arc<FrameView>>,
}

/// Errors from processing one frame; the server logs them and commands a stop.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("frame {sequence}: {detail}")]
    BadFrame { sequence: u64, detail: String },
    #[error("pipeline: {0}")]
    Pipeline(String),
}

/// Turns frames into steering decisions. One instance per rover connection.
pub trait FrameProcessor: Send {
    fn process(&mut self, frame: &CloudFrame, ctx: &FrameContext) -> Result<Decision, ProcessError>;

    /// Sets (or clears) the goal to plan towards, in the odometry frame: the
    /// operator's goal from the dashboard. False when this processor plans
    /// without goals (the operator is told).
    fn set_goal(&mut self, goal: Option<[f32; 2]>) -> bool {
        let _ = goal;
        false
    }
}
