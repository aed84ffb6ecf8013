//! A deterministic D435-like test pattern as a frame source (no camera, no simulator):
//! ground, boxes, z²-growing noise and holes, from [`protocol::depth_codec::synthetic_frame`].

use std::time::{Duration, Instant};

use protocol::camera::{Extrinsics, Intrinsics};

use super::{Frame, FrameSource, Pacing, SourceError, SourceInfo};

/// Parameters of the [`SyntheticSource`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticParams {
    pub width: u32,
    pub height: u32,
    pub fps: f32,
    /// Frames to deliver; `None` = endless.
    pub frames: Option<u64>,
    /// Seed of the first frame (frame i uses seed + i).
    pub seed: u64,
    pub pacing: Pacing,
}

impl Default for SyntheticParams {
    fn default() -> Self {
        SyntheticParams {
            width: 848,
            height: 480,
            fps: 30.0,
            frames: None,
            seed: 1,
            pacing: Pacing::RealTime,
        }
    }
}

impl SyntheticParams {
    pub fn validate(&self) -> Result<(), SourceError> {
        let bad = |d: String| SourceError::Input {
            path: "synthetic".into(),
            detail: d,
        };
        protocol::depth_codec::checked_pixels(self.width, self.height)
            .map_err(|e| bad(e.to_string()))?;
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(bad(format!("fps must be > 0 (got {})", self.fps)));
        }
        Ok(())
    }
}

/// Synthetic frames at a fixed rate.
pub struct SyntheticSource {
    p: SyntheticParams,
    intrinsics: Intrinsics,
    extrinsics: Extrinsics,
    next: u64,
    start: Option<Instant>,
}

impl SyntheticSource {
    pub fn new(p: SyntheticParams) -> Result<Self, SourceError> {
        p.validate()?;
        // Same field of view as the generator uses.
        let intrinsics =
            Intrinsics::from_fov(p.width, p.height, 87f32.to_radians(), 58f32.to_radians());
        Ok(SyntheticSource {
            p,
            intrinsics,
            extrinsics: Extrinsics::default(),
            next: 0,
            start: None,
        })
    }
}

impl FrameSource for SyntheticSource {
    fn info(&self) -> SourceInfo {
        SourceInfo {
            camera_model: "synthetic D435-like".into(),
            intrinsics: self.intrinsics,
            extrinsics: self.extrinsics,
            depth_unit_m: 0.001,
            fps: Some(self.p.fps),
        }
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.p.frames.is_some_and(|n| self.next >= n) {
            return Ok(None);
        }
        let seq = self.next;
        let capture_us = (seq as f64 * 1e6 / self.p.fps as f64).round() as u64;
        let depth = protocol::depth_codec::synthetic_frame(
            self.p.width,
            self.p.height,
            self.p.seed.wrapping_add(seq),
        );
        if self.p.pacing == Pacing::RealTime {
            let t0 = *self.start.get_or_insert_with(Instant::now);
            if let Some(w) =
                (t0 + Duration::from_micros(capture_us)).checked_duration_since(Instant::now())
            {
                std::thread::sleep(w);
            }
        }
        self.next += 1;
        Ok(Some(Frame {
            sequence: seq,
            capture_us,
            intrinsics: self.intrinsics,
            extrinsics: self.extrinsics,
            depth,
            odometry: None,
        }))
    }
}
