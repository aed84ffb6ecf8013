//! L-shape fitting: the rectangle that best fits the seen outline of a body,
//! by the closeness criterion of Zhang et al., "Efficient L-Shape Fitting for
//! Vehicle Detection Using Laser Scanners" (IEEE IV 2017): over orientations,
//! the one whose bounding rectangle has the seen points nearest its edges.
//!
//! A box seen from near is not where a round body with the same outline would
//! be: its centre lies behind the middle of its near face along the face's
//! normal, not along the line of sight. The tracker measures box-like bodies
//! with this fit (`detect_and_plan::cluster_measurements`).

/// A fitted rectangle (ground plane, the points' frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rectangle {
    pub centre: [f32; 2],
    /// Half the extent along the rectangle's axes (m).
    pub half_extents: [f32; 2],
    /// Orientation of its first axis (rad).
    pub yaw_rad: f32,
    /// Mean squared distance of the points to the nearest edge (m²).
    pub residual_m2: f32,
}

/// Points nearer an edge than this (m) count as on it (the criterion's d₀).
const ON_EDGE_M: f32 = 0.01;
/// Orientations searched: every `COARSE_RAD` over a quarter turn, then every
/// `FINE_RAD` round the best.
const COARSE_RAD: f32 = 3.0 * std::f32::consts::PI / 180.0;
const FINE_RAD: f32 = 0.5 * std::f32::consts::PI / 180.0;
/// A face that spans less than this angle from the camera (rad, about 3°) is
/// seen at a grazing angle, in a few stray pixels, or not at all: the length
/// along it is not seen.
const GRAZING_RAD: f32 = 0.05;

/// `p` in the axes of a rectangle whose orientation has sine `s` and cosine `c`.
fn to_axes(p: [f32; 2], s: f32, c: f32) -> [f32; 2] {
    [c * p[0] + s * p[1], -s * p[0] + c * p[1]]
}

/// How far `q` (in the rectangle's axes) lies from the nearest edge of `lo..hi`.
fn edge_distance(q: [f32; 2], lo: [f32; 2], hi: [f32; 2]) -> f32 {
    (0..2).map(|k| (q[k] - lo[k]).min(hi[k] - q[k])).fold(f32::MAX, f32::min)
}

/// Extents of the points along the axes at `yaw` and the closeness score.
fn bounds(points: &[[f32; 2]], yaw: f32) -> ([f32; 2], [f32; 2], f32) {
    let (s, c) = yaw.sin_cos();
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    for p in points {
        let q = to_axes(*p, s, c);
        for k in 0..2 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    let score = points.iter().map(|p| 1.0 / edge_distance(to_axes(*p, s, c), lo, hi).max(ON_EDGE_M)).sum();
    (lo, hi, score)
}

/// The best-fitting rectangle of `points` seen from `camera`. A length whose
/// face the camera does not see, or sees at a grazing angle (a face seen
/// head-on hides the body's depth), is taken to be at least the other (a
/// square, as for a round body), reaching away from the camera. None for
/// fewer than three points.
pub fn fit(points: &[[f32; 2]], camera: [f32; 2]) -> Option<Rectangle> {
    if points.len() < 3 {
        return None;
    }
    let best_of = |yaws: &mut dyn Iterator<Item = f32>| yaws.map(|y| (y, bounds(points, y).2)).max_by(|a, b| a.1.total_cmp(&b.1)).map(|(y, _)| y);
    let quarter = std::f32::consts::FRAC_PI_2;
    let coarse = best_of(&mut (0..(quarter / COARSE_RAD).round() as i32).map(|i| i as f32 * COARSE_RAD))?;
    let steps = (COARSE_RAD / FINE_RAD).round() as i32;
    let yaw = best_of(&mut (-steps..=steps).map(|i| coarse + i as f32 * FINE_RAD))?;
    let (mut lo, mut hi, _) = bounds(points, yaw);
    let (s, c) = yaw.sin_cos();
    let residual_m2 = points.iter().map(|p| edge_distance(to_axes(*p, s, c), lo, hi).powi(2)).sum::<f32>() / points.len() as f32;
    let cam = to_axes(camera, s, c);
    let extent = [hi[0] - lo[0], hi[1] - lo[1]];
    // The length along axis k is seen on the face that runs along it, the one
    // on the camera's side across it (none when the camera is level with the body).
    let seen_well = |k: usize| {
        let j = 1 - k;
        let across = if cam[j] < lo[j] { lo[j] } else if cam[j] > hi[j] { hi[j] } else { return false };
        let end = |along: f32| {
            let mut q = [0.0f32; 2];
            q[k] = along - cam[k];
            q[j] = across - cam[j];
            q[1].atan2(q[0])
        };
        let mut span = (end(hi[k]) - end(lo[k])).abs();
        if span > std::f32::consts::PI {
            span = 2.0 * std::f32::consts::PI - span;
        }
        span >= GRAZING_RAD
    };
    let well = [seen_well(0), seen_well(1)];
    for k in 0..2 {
        let other = extent[1 - k];
        if !well[k] && extent[k] < other {
            // The body goes on behind what is seen of this length, away from the camera.
            if cam[k] <= 0.5 * (lo[k] + hi[k]) {
                hi[k] = lo[k] + other;
            } else {
                lo[k] = hi[k] - other;
            }
        }
    }
    let mid = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    Some(Rectangle {
        centre: [c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]],
        half_extents: [0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1])],
        yaw_rad: yaw,
        residual_m2,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The points of a rectangle's sides that a camera at `cam` sees (each side facing it, sampled every 1 cm).
    fn seen_sides(centre: [f32; 2], half: [f32; 2], yaw_deg: f32, cam: [f32; 2]) -> Vec<[f32; 2]> {
        let (s, c) = yaw_deg.to_radians().sin_cos();
        let at = |u: f32, v: f32| [centre[0] + c * u - s * v, centre[1] + s * u + c * v];
        let mut out = Vec::new();
        for (k, sign) in [(0usize, 1.0f32), (0, -1.0), (1, 1.0), (1, -1.0)] {
            // Outward normal of this side and whether the camera is in front of it.
            let n = if k == 0 { [c * sign, s * sign] } else { [-s * sign, c * sign] };
            let mid = if k == 0 { at(sign * half[0], 0.0) } else { at(0.0, sign * half[1]) };
            if (cam[0] - mid[0]) * n[0] + (cam[1] - mid[1]) * n[1] <= 0.0 {
                continue;
            }
            let len = half[1 - k];
            let steps = (2.0 * len / 0.01) as i32;
            for i in 0..=steps {
                let t = -len + i as f32 * 0.01;
                out.push(if k == 0 { at(sign * half[0], t) } else { at(t, sign * half[1]) });
            }
        }
        out
    }

    #[test]
    fn a_box_seen_from_near_is_fitted_at_its_centre() {
        let cam = [0.0, 0.0];
        // Face-on and corner-on, straight ahead and off to the side, near and far.
        for (centre, yaw) in [([1.0, 0.0], 0.0), ([1.0, 0.3], 0.0), ([1.0, -0.35], 0.0), ([1.2, 0.4], 30.0), ([2.5, -0.8], 45.0), ([0.9, 0.2], 80.0)] {
            let pts = seen_sides(centre, [0.25, 0.25], yaw, cam);
            let r = fit(&pts, cam).unwrap();
            let err = (r.centre[0] - centre[0]).hypot(r.centre[1] - centre[1]);
            assert!(err < 0.02, "0.5 m box at {centre:?}, {yaw}°: fitted {r:?}, {err:.3} m off");
        }
        // A long box seen on two sides keeps its own proportions.
        let pts = seen_sides([1.5, 0.5], [0.4, 0.15], 60.0, cam);
        let r = fit(&pts, cam).unwrap();
        assert!((r.centre[0] - 1.5).hypot(r.centre[1] - 0.5) < 0.02, "{r:?}");
    }

    #[test]
    fn an_arc_fits_a_rectangle_worse_than_a_box_side() {
        let cam = [0.0, 0.0];
        let arc: Vec<[f32; 2]> = (-40..=40).map(|i| (i as f32 * 2.0).to_radians()).map(|a| [1.25 - 0.25 * a.cos(), 0.25 * a.sin()]).collect();
        let box_ = seen_sides([1.25, 0.0], [0.25, 0.25], 30.0, cam);
        let (ra, rb) = (fit(&arc, cam).unwrap(), fit(&box_, cam).unwrap());
        assert!(rb.residual_m2 < 1e-4 && ra.residual_m2 > 10.0 * rb.residual_m2, "box {rb:?}, arc {ra:?}");
        assert!(fit(&arc[..2], cam).is_none());
    }
}
