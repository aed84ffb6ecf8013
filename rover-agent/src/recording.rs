//! Capture files as a frame source: the format itself (writer, reader,
//! summary) is the `rover-recording` crate, re-exported here.

use std::path::Path;
use std::time::Instant;

pub use rover_recording::*;

use crate::source::{FrameSource, Pacing, SourceError};

/// Plays a capture file as a [`FrameSource`]: same frames, same order, same
/// capture times every run; paced by [`Pacing`].
pub struct ReplaySource {
    reader: RecordingReader,
    pacing: Pacing,
    /// When the previous frame was due, and its capture time (real-time pacing).
    prev: Option<(Instant, u64)>,
    ended: bool,
}

impl ReplaySource {
    pub fn open(path: &Path, pacing: Pacing) -> Result<Self, RecordingError> {
        Ok(ReplaySource {
            reader: RecordingReader::open(path)?,
            pacing,
            prev: None,
            ended: false,
        })
    }

    /// Where the recording was damaged, once playback reached it.
    pub fn damage(&self) -> Option<&Damage> {
        self.reader.damage()
    }
}

impl FrameSource for ReplaySource {
    fn info(&self) -> SourceInfo {
        let h = self.reader.header();
        SourceInfo {
            camera_model: h.camera_model.clone(),
            intrinsics: h.intrinsics,
            extrinsics: h.extrinsics,
            depth_unit_m: h.depth_unit_m,
            fps: h.fps,
        }
    }

    /// The next recorded frame. Damage in the file is reported once as
    /// [`SourceError::Input`] (frames before it were delivered), then the stream ends.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.ended {
            return Ok(None);
        }
        let path = self.reader.path().display().to_string();
        let input = |detail: String| SourceError::Input {
            path: path.clone(),
            detail,
        };
        let rec = match self.reader.next_record() {
            Ok(Some(rec)) => rec,
            Ok(None) => {
                self.ended = true;
                return match self.reader.damage() {
                    Some(d) => Err(input(format!("recording damaged, replay stops: {d}"))),
                    None => Ok(None),
                };
            }
            Err(e) => {
                self.ended = true;
                return Err(input(e.to_string()));
            }
        };
        let frame = rec
            .decode()
            .map_err(|e| input(format!("frame {}: {e}", rec.sequence)))?;
        if self.pacing == Pacing::RealTime {
            let now = Instant::now();
            let due = match self.prev {
                None => now,
                Some((prev_due, prev_capture)) => prev_due + replay_gap(prev_capture, rec.capture_us),
            };
            self.prev = Some((due, rec.capture_us));
            if let Some(wait) = due.checked_duration_since(now) {
                std::thread::sleep(wait);
            }
        }
        Ok(Some(frame))
    }
}
