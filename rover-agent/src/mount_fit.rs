//! Fitting the camera's mount from frames of flat floor (`rover-agent
//! calibrate-mount`): the floor plane in each frame gives the camera's
//! height above it, its pitch and its roll. (Where it sits forward and
//! sideways, and its yaw, the floor cannot tell.)
//!
//! Per frame: a coarse search over pitch and roll for the orientation under
//! which the most points lie at one height (a 1 cm histogram's peak: the
//! floor, whatever else is in view), then a least-squares plane through the
//! points within 2 cm of it. Over frames: the mean, and its standard error.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use protocol::camera::{deproject, DepthImage, Intrinsics, RangeLimits};

/// Points sampled per frame for the coarse search (evenly).
const SEARCH_POINTS: usize = 3000;
/// Coarse search range and step (degrees).
const PITCH_RANGE_DEG: (f32, f32) = (-15.0, 75.0);
const ROLL_RANGE_DEG: (f32, f32) = (-20.0, 20.0);
const STEP_DEG: f32 = 1.0;
/// Height histogram bin, and the band round the floor kept for the fine fit (m).
const BIN_M: f32 = 0.01;
const INLIER_BAND_M: f32 = 0.02;
/// A frame whose floor holds fewer points than this fraction is not used.
const MIN_FLOOR_FRACTION: f32 = 0.2;

/// The floor as one frame sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorFit {
    /// Camera height above the floor (m).
    pub height_m: f32,
    /// Downward tilt of the optical axis (degrees, positive looks down).
    pub pitch_deg: f32,
    /// Roll about the optical axis (degrees, positive clockwise seen from behind).
    pub roll_deg: f32,
    /// Points on the floor, and their RMS distance from the fitted plane (m).
    pub inliers: usize,
    pub rms_m: f32,
}

/// Up (the floor's normal) in the optical frame for a camera at `pitch`,
/// `roll` (rad): the rover's z axis seen from the camera (see
/// `Extrinsics::camera_to_rover`, yaw 0).
fn up_in_optical(pitch: f32, roll: f32) -> [f32; 3] {
    // Body-aligned camera frame (x fwd, y left, z up): (-sin p, cos p sin r, cos p cos r);
    // optical (x right, y down, z fwd) = (-y_b, -z_b, x_b).
    let (sp, cp) = pitch.sin_cos();
    let (sr, cr) = roll.sin_cos();
    [-(cp * sr), -(cp * cr), -sp]
}

/// Pitch and roll (rad) of a camera whose optical frame sees up as `n` (unit).
fn angles_of_up(n: [f32; 3]) -> (f32, f32) {
    let (xb, yb, zb) = (n[2], -n[0], -n[1]);
    ((-xb).clamp(-1.0, 1.0).asin(), yb.atan2(zb))
}

/// The floor of one frame's points (optical frame), if one holds enough of them.
pub fn fit_floor(points: &[[f32; 3]]) -> Option<FloorFit> {
    if points.len() < 100 {
        return None;
    }
    let step = points.len().div_ceil(SEARCH_POINTS).max(1);
    let sample: Vec<[f32; 3]> = points.iter().step_by(step).copied().collect();
    // Coarse: the orientation whose height histogram has the tallest peak.
    let mut best = (0usize, 0.0f32, 0.0f32, 0.0f32);
    let mut hist = vec![0usize; 2048];
    let mut pitch = PITCH_RANGE_DEG.0;
    while pitch <= PITCH_RANGE_DEG.1 {
        let mut roll = ROLL_RANGE_DEG.0;
        while roll <= ROLL_RANGE_DEG.1 {
            let up = up_in_optical(pitch.to_radians(), roll.to_radians());
            hist.iter_mut().for_each(|h| *h = 0);
            for p in &sample {
                // Height of the camera above the point's level: -(up · p).
                let h = -(up[0] * p[0] + up[1] * p[1] + up[2] * p[2]);
                if h > 0.0 {
                    let bin = (h / BIN_M) as usize;
                    if bin < hist.len() {
                        hist[bin] += 1;
                    }
                }
            }
            if let Some((bin, &count)) = hist.iter().enumerate().max_by_key(|(_, c)| **c) {
                if count > best.0 {
                    best = (count, pitch, roll, (bin as f32 + 0.5) * BIN_M);
                }
            }
            roll += STEP_DEG;
        }
        pitch += STEP_DEG;
    }
    let (_, pitch, roll, height) = best;
    let up = up_in_optical(pitch.to_radians(), roll.to_radians());
    // Fine: least squares through the points near that floor (two passes, the band tightening on the fit).
    let mut plane = (Vector3::new(up[0], up[1], up[2]), height);
    let mut inliers: Vec<Vector3<f32>> = Vec::new();
    for _ in 0..2 {
        let (n, d) = plane;
        inliers.clear();
        inliers.extend(points.iter().map(|p| Vector3::new(p[0], p[1], p[2])).filter(|p| (n.dot(p) + d).abs() < INLIER_BAND_M));
        if (inliers.len() as f32) < MIN_FLOOR_FRACTION * points.len() as f32 {
            return None;
        }
        let c = inliers.iter().sum::<Vector3<f32>>() / inliers.len() as f32;
        let cov: Matrix3<f32> = inliers.iter().map(|p| (p - c) * (p - c).transpose()).sum();
        let eig = SymmetricEigen::new(cov);
        let i = eig.eigenvalues.imin();
        let mut normal = eig.eigenvectors.column(i).into_owned();
        // Up points towards the camera: the camera (origin) is on the positive side.
        if normal.dot(&c) > 0.0 {
            normal = -normal;
        }
        plane = (normal, -normal.dot(&c));
    }
    let (n, d) = plane;
    let rms = (inliers.iter().map(|p| (n.dot(p) + d).powi(2)).sum::<f32>() / inliers.len() as f32).sqrt();
    let (pitch, roll) = angles_of_up([n.x, n.y, n.z]);
    Some(FloorFit { height_m: d, pitch_deg: pitch.to_degrees(), roll_deg: roll.to_degrees(), inliers: inliers.len(), rms_m: rms })
}

/// [`fit_floor`] on a depth image (deprojected within the default range, every other pixel).
pub fn fit_floor_in_depth(depth: &DepthImage, intr: &Intrinsics) -> Option<FloorFit> {
    let mut points = Vec::new();
    deproject(depth, intr, RangeLimits::default(), 2, &mut points).ok()?;
    fit_floor(&points)
}

/// The mean of several frames' fits and its standard error (one sigma).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MountEstimate {
    pub frames: usize,
    pub height_m: f32,
    pub height_sigma_m: f32,
    pub pitch_deg: f32,
    pub pitch_sigma_deg: f32,
    pub roll_deg: f32,
    pub roll_sigma_deg: f32,
    /// Mean RMS distance of the floor points from their plane (m): the depth noise, or a floor that is not flat.
    pub floor_rms_m: f32,
}

/// Combines per-frame fits; None without any.
pub fn combine(fits: &[FloorFit]) -> Option<MountEstimate> {
    if fits.is_empty() {
        return None;
    }
    let n = fits.len() as f32;
    let stat = |f: fn(&FloorFit) -> f32| {
        let mean = fits.iter().map(f).sum::<f32>() / n;
        let var = if fits.len() > 1 { fits.iter().map(|x| (f(x) - mean).powi(2)).sum::<f32>() / (n - 1.0) } else { 0.0 };
        (mean, (var / n).sqrt())
    };
    let (h, hs) = stat(|f| f.height_m);
    let (p, ps) = stat(|f| f.pitch_deg);
    let (r, rs) = stat(|f| f.roll_deg);
    Some(MountEstimate {
        frames: fits.len(),
        height_m: h,
        height_sigma_m: hs,
        pitch_deg: p,
        pitch_sigma_deg: ps,
        roll_deg: r,
        roll_sigma_deg: rs,
        floor_rms_m: fits.iter().map(|f| f.rms_m).sum::<f32>() / n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::camera::Extrinsics;

    /// Points of a floor seen by a camera at `e`, plus a wall of clutter.
    fn floor_points(e: &Extrinsics) -> Vec<[f32; 3]> {
        let (r, t) = e.camera_to_rover();
        // Rover → optical: p_o = Rᵀ (p_r − t).
        let to_optical = |p: [f32; 3]| {
            let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
            [0, 1, 2].map(|j| r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2])
        };
        let mut v = Vec::new();
        for i in 0..60 {
            for j in 0..40 {
                v.push(to_optical([0.8 + i as f32 * 0.05, -1.0 + j as f32 * 0.05, 0.0]));
            }
        }
        // A box 2 m ahead, 0.5 m tall: not floor.
        for i in 0..20 {
            for k in 0..20 {
                v.push(to_optical([2.0, -0.25 + i as f32 * 0.025, k as f32 * 0.025]));
            }
        }
        v
    }

    #[test]
    fn the_floor_gives_back_the_mount_it_was_seen_from() {
        for (h, pitch, roll) in [(0.25, 10.0, 0.0), (0.40, 25.0, 3.0), (0.15, 2.0, -4.0), (0.8, 45.0, 1.5)] {
            let e = Extrinsics { height_m: h, pitch_rad: f32::to_radians(pitch), roll_rad: f32::to_radians(roll), ..Extrinsics::default() };
            let f = fit_floor(&floor_points(&e)).expect("a floor");
            assert!((f.height_m - h).abs() < 1e-3, "{h} {pitch} {roll}: {f:?}");
            assert!((f.pitch_deg - pitch).abs() < 0.05 && (f.roll_deg - roll).abs() < 0.05, "{h} {pitch} {roll}: {f:?}");
            assert_eq!(f.inliers, 60 * 40 + 20, "the floor and the box's bottom row");
        }
    }

    #[test]
    fn no_floor_is_no_fit_and_the_estimate_has_its_spread() {
        // A wall only: points all at one depth ahead.
        let wall: Vec<[f32; 3]> = (0..2000).map(|i| [(i % 50) as f32 * 0.02 - 0.5, (i / 50) as f32 * 0.02 - 0.4, 2.0]).collect();
        // A wall is a plane too, but seen as a floor it would be a camera looking straight down.
        if let Some(f) = fit_floor(&wall) {
            assert!(f.pitch_deg > 60.0, "{f:?}");
        }
        assert!(fit_floor(&[[0.0, 1.0, 1.0]; 10]).is_none());
        assert!(combine(&[]).is_none());
        let fits = [10.0, 10.2, 9.8, 10.0].map(|p| FloorFit { height_m: 0.3, pitch_deg: p, roll_deg: 0.0, inliers: 100, rms_m: 0.004 });
        let m = combine(&fits).unwrap();
        assert_eq!((m.frames, m.height_m, m.height_sigma_m), (4, 0.3, 0.0));
        assert!((m.pitch_deg - 10.0).abs() < 1e-5 && (m.pitch_sigma_deg - 0.0816).abs() < 1e-3, "{m:?}");
    }
}
