//! Cloud building on the rover: depth + intrinsics to points, and to the
//! compact wire form ([`CloudFrame`]: organized depth + intrinsics).
//!
//! Deprojection itself is [`protocol::camera::deproject`], which the station
//! also calls on the depth it decodes, so both ends build the same points.

use protocol::camera::{deproject, CameraError, RangeLimits};
use protocol::depth_codec::{self, CodecError};
use protocol::messages::{CloudFrame, CodecId};
use serde::{Deserialize, Serialize};

use crate::source::Frame;

/// How the rover turns a depth frame into points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CloudParams {
    /// Depths outside these limits (and 0) give no point.
    pub range: RangeLimits,
    /// Keep every n-th pixel in both directions (1 = all).
    pub decimation: u32,
    /// Transform points into the rover frame with the frame's extrinsics
    /// (otherwise they stay in the camera's optical frame).
    pub rover_frame: bool,
}

impl Default for CloudParams {
    fn default() -> Self {
        CloudParams {
            range: RangeLimits::default(),
            decimation: 1,
            rover_frame: false,
        }
    }
}

/// Errors of cloud building.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CloudError {
    #[error("cloud parameters: {0}")]
    Invalid(String),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error(transparent)]
    Codec(#[from] CodecError),
}

impl CloudParams {
    pub fn validate(&self) -> Result<(), CloudError> {
        let r = self.range;
        if !(r.min_m.is_finite() && r.max_m.is_finite() && r.min_m >= 0.0 && r.max_m > r.min_m) {
            return Err(CloudError::Invalid(format!(
                "range limits must satisfy 0 ≤ min < max (got {} .. {})",
                r.min_m, r.max_m
            )));
        }
        if !(1..=16).contains(&self.decimation) {
            return Err(CloudError::Invalid(format!(
                "decimation must be 1..=16 (got {})",
                self.decimation
            )));
        }
        Ok(())
    }
}

/// Builds the points of `frame` (camera frame, or rover frame if asked), row-major pixel order.
pub fn build_cloud(
    frame: &Frame,
    params: &CloudParams,
    out: &mut Vec<[f32; 3]>,
) -> Result<(), CloudError> {
    params.validate()?;
    deproject(
        &frame.depth,
        &frame.intrinsics,
        params.range,
        params.decimation,
        out,
    )?;
    if params.rover_frame {
        frame.extrinsics.to_rover_frame(out);
    }
    Ok(())
}

/// Compresses `frame` for the link: decimated (intrinsics scaled to match) and
/// encoded with `codec`. `sent_us` is left 0 for the link to stamp.
///
/// The station rebuilds the depth with [`protocol::depth_codec::decode_frame`]
/// and deprojects it with the frame's intrinsics; with a lossless codec and
/// decimation 1 that gives exactly the points [`build_cloud`] gives here.
pub fn encode_frame(
    frame: &Frame,
    codec: CodecId,
    decimation: u32,
) -> Result<CloudFrame, CloudError> {
    if !(1..=16).contains(&decimation) {
        return Err(CloudError::Invalid(format!(
            "decimation must be 1..=16 (got {decimation})"
        )));
    }
    frame.intrinsics.validate()?;
    let (depth, intrinsics) = depth_codec::decimate(&frame.depth, &frame.intrinsics, decimation);
    let mut payload = Vec::new();
    depth_codec::encode(codec, &depth, &mut payload)?;
    Ok(CloudFrame {
        sequence: frame.sequence,
        capture_us: frame.capture_us,
        source_us: frame.capture_us,
        sent_us: 0,
        codec,
        width: depth.width,
        height: depth.height,
        intrinsics,
        odometry: frame.odometry,
        payload,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::camera::Intrinsics;

    fn frame() -> Frame {
        let depth = depth_codec::synthetic_frame(848, 480, 9);
        Frame {
            sequence: 4,
            capture_us: 123_456,
            intrinsics: Intrinsics::d435_848x480(),
            extrinsics: Default::default(),
            depth,
            odometry: None,
        }
    }

    #[test]
    fn station_rebuilds_the_rovers_points_from_a_lossless_wire_frame() {
        let f = frame();
        let p = CloudParams::default();
        let mut rover = Vec::new();
        build_cloud(&f, &p, &mut rover).unwrap();
        assert!(rover.len() > 100_000, "{}", rover.len());
        let wire = encode_frame(&f, CodecId::DepthLossless, 1).unwrap();
        let depth = depth_codec::decode_frame(&wire, f.depth.depth_unit_m).unwrap();
        let mut station = Vec::new();
        deproject(&depth, &wire.intrinsics, p.range, 1, &mut station).unwrap();
        assert_eq!(rover, station);
    }

    #[test]
    fn range_limits_drop_near_far_and_zero() {
        let mut f = frame();
        f.depth.data.fill(0);
        f.depth.data[0] = 50; // 5 cm
        f.depth.data[1] = 1000;
        f.depth.data[2] = 7000; // beyond 6 m
        let mut pts = Vec::new();
        build_cloud(&f, &CloudParams::default(), &mut pts).unwrap();
        assert_eq!(pts.len(), 1);
        assert!((pts[0][2] - 1.0).abs() < 1e-6);
        let far = CloudParams {
            range: RangeLimits {
                min_m: 0.1,
                max_m: 8.0,
            },
            ..Default::default()
        };
        build_cloud(&f, &far, &mut pts).unwrap();
        assert_eq!(pts.len(), 2);
    }

    #[test]
    fn decimated_wire_frame_matches_decimated_cloud() {
        let f = frame();
        let p = CloudParams {
            decimation: 2,
            ..Default::default()
        };
        let mut rover = Vec::new();
        build_cloud(&f, &p, &mut rover).unwrap();
        let wire = encode_frame(&f, CodecId::DepthLossless, 2).unwrap();
        assert_eq!((wire.width, wire.height), (424, 240));
        let depth = depth_codec::decode_frame(&wire, 0.001).unwrap();
        let mut station = Vec::new();
        deproject(&depth, &wire.intrinsics, p.range, 1, &mut station).unwrap();
        assert_eq!(rover.len(), station.len());
        for (a, b) in rover.iter().zip(&station) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-5, "{a:?} {b:?}");
            }
        }
    }

    #[test]
    fn rover_frame_puts_the_ground_near_zero_height() {
        let f = frame();
        let p = CloudParams {
            rover_frame: true,
            ..Default::default()
        };
        let mut pts = Vec::new();
        build_cloud(&f, &p, &mut pts).unwrap();
        // Most of the synthetic scene is ground: the median height must be ~0 (noise grows with z²).
        let mut z: Vec<f32> = pts.iter().map(|p| p[2]).collect();
        z.sort_by(f32::total_cmp);
        assert!(
            z[z.len() / 2].abs() < 0.05,
            "median height {}",
            z[z.len() / 2]
        );
    }

    #[test]
    fn bad_parameters_are_errors() {
        let f = frame();
        let mut out = Vec::new();
        let bad = CloudParams {
            decimation: 0,
            ..Default::default()
        };
        assert!(matches!(
            build_cloud(&f, &bad, &mut out),
            Err(CloudError::Invalid(_))
        ));
        let bad = CloudParams {
            range: RangeLimits {
                min_m: 2.0,
                max_m: 1.0,
            },
            ..Default::default()
        };
        assert!(build_cloud(&f, &bad, &mut out).is_err());
        assert!(encode_frame(&f, CodecId::QuantizedPoints, 1).is_err());
        let mut g = f.clone();
        g.depth.data.pop();
        assert!(encode_frame(&g, CodecId::DepthLossless, 1).is_err());
    }
}
