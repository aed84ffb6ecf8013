//! Frame sources: live D435, librealsense recordings, our own recordings, PCD
//! sequences and the simulator's virtual camera, all behind one trait, so the
//! rest of the agent runs one code path whatever the input.

pub use rover_recording::{Frame, SourceInfo};

/// Errors a source reports.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// No frame arrived within the timeout (camera stall, USB hiccup). The
    /// caller keeps the rover stopped and may call again: the source restarts.
    #[error("no frame within {timeout_ms} ms: {detail}")]
    Stalled { timeout_ms: u64, detail: String },
    /// The input is unreadable; frames already delivered stay valid.
    #[error("{path}: {detail}")]
    Input { path: String, detail: String },
    #[error("camera: {0}")]
    Device(String),
}

/// A source of depth frames. `next_frame` blocks until the next frame is due
/// (real-time sources) or returns at once (as-fast-as-possible replays).
pub trait FrameSource: Send {
    fn info(&self) -> SourceInfo;
    /// The next frame, or `Ok(None)` at the end of a finite stream.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;
}

pub mod pcd;
#[cfg(feature = "realsense")]
pub mod realsense;
pub mod realsense_params;
#[cfg(feature = "sim")]
pub mod sim;
pub mod synthetic;

pub use crate::recording::ReplaySource;

/// How a finite source (a recording, a PCD sequence) delivers its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pacing {
    /// At the recorded pace: `next_frame` waits until the frame's capture time
    /// (relative to the first frame) has passed on the wall clock.
    #[default]
    RealTime,
    /// Each call returns the next frame at once.
    AsFastAsPossible,
    /// One frame per [`FrameSource::next_frame`] call, with no waiting, for
    /// stepping through a recording by hand; same as `AsFastAsPossible` for
    /// the source, named so callers can tell the user they are stepping.
    Stepped,
}

impl std::str::FromStr for Pacing {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "real-time" | "realtime" => Ok(Pacing::RealTime),
            "fast" | "as-fast-as-possible" => Ok(Pacing::AsFastAsPossible),
            "step" | "stepped" => Ok(Pacing::Stepped),
            _ => Err(format!("pacing {s:?}: use real-time, fast or stepped")),
        }
    }
}
