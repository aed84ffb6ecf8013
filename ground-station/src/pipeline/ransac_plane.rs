//! RANSAC ground-plane fit (PCL `SACSegmentation` with `SACMODEL_PLANE`,
//! `SAC_RANSAC` and `setOptimizeCoefficients(true)`), with an optional prior
//! on the plane's normal like `SACMODEL_PERPENDICULAR_PLANE`.

use nalgebra::{Matrix3, SymmetricEigen};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::PipelineError;

/// Parameters of [`ransac_plane`].
///
/// Defaults suit a D435 on a rover in the rover frame: 2 cm inlier band (the
/// D435's depth noise at 2 m is ~1–2 cm), ground normal within 15° of +z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RansacParams {
    /// Inlier band: points closer than this to the plane (m) are ground. Must be > 0 and finite.
    pub distance: f32,
    /// Upper bound on RANSAC trials. Must be ≥ 1.
    pub max_iterations: u32,
    /// Wanted probability of drawing at least one outlier-free sample; sets the
    /// adaptive trial count `log(1-p) / log(1 - w³)` (PCL). Must be in (0, 1).
    pub probability: f64,
    /// Refit the plane by least squares on the inliers and reselect them (PCL `setOptimizeCoefficients`).
    pub refine: bool,
    /// If set, only planes whose normal is within `max_tilt_deg` of this axis
    /// (either direction) are accepted. Need not be unit length, must not be zero.
    /// In TOML or JSON: `[x, y, z]`, or `"none"` for no prior (PCL's plain plane model).
    #[serde(with = "up_axis_text")]
    pub up_axis: Option<[f32; 3]>,
    /// Largest accepted angle between the normal and `up_axis` (degrees), in (0, 90].
    pub max_tilt_deg: f32,
    /// Seed of the sample generator (ChaCha8): same seed and input → same plane.
    pub seed: u64,
}

/// `up_axis` as `[x, y, z]` or `"none"`: TOML has no null, and "no prior"
/// must be writable in a params file.
mod up_axis_text {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<[f32; 3]>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(axis) => axis.serialize(s),
            None => s.serialize_str("none"),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f32; 3]>, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Up {
            Axis([f32; 3]),
            Word(String),
        }
        match Up::deserialize(d)? {
            Up::Axis(a) => Ok(Some(a)),
            Up::Word(w) if w.eq_ignore_ascii_case("none") => Ok(None),
            Up::Word(w) => Err(D::Error::custom(format!("{w:?}: expected [x, y, z] or \"none\""))),
        }
    }
}

impl Default for RansacParams {
    fn default() -> Self {
        RansacParams {
            distance: 0.02,
            max_iterations: 1000,
            probability: 0.99,
            refine: true,
            up_axis: Some([0.0, 0.0, 1.0]),
            max_tilt_deg: 15.0,
            seed: 0,
        }
    }
}

impl RansacParams {
    /// Checks every field's range (see the field docs).
    pub fn validate(&self) -> Result<(), PipelineError> {
        if !(self.distance.is_finite() && self.distance > 0.0) {
            return Err(PipelineError::param("ransac.distance", format!("must be > 0 and finite, got {}", self.distance)));
        }
        if self.max_iterations == 0 {
            return Err(PipelineError::param("ransac.max_iterations", "must be at least 1, got 0".into()));
        }
        if !(self.probability > 0.0 && self.probability < 1.0) {
            return Err(PipelineError::param("ransac.probability", format!("must be in (0, 1), got {}", self.probability)));
        }
        if let Some(a) = self.up_axis {
            let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
            if !(n.is_finite() && n > 0.0) {
                return Err(PipelineError::param("ransac.up_axis", format!("must be a non-zero finite vector, got {a:?}")));
            }
            if !(self.max_tilt_deg > 0.0 && self.max_tilt_deg <= 90.0) {
                return Err(PipelineError::param("ransac.max_tilt_deg", format!("must be in (0, 90], got {}", self.max_tilt_deg)));
            }
        }
        Ok(())
    }
}

/// A fitted plane `a·x + b·y + c·z + d = 0` (unit normal) and its inliers.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneFit {
    pub coefficients: [f32; 4],
    /// Indices of the points within `distance` of the plane, ascending.
    pub inliers: Vec<u32>,
    /// RANSAC trials run.
    pub iterations: u32,
}

/// Fits the dominant plane of `points` (finite) by RANSAC.
///
/// Follows PCL 1.13's `RandomSampleConsensus::computeModel`: three distinct
/// random points per trial (collinear samples redrawn), a trial counts the
/// points with `|n·p + d| < distance`, the trial count adapts to the best
/// inlier ratio, then (if `refine`) the normal becomes the smallest
/// eigenvector of the inliers' covariance and the inliers are reselected.
/// Errors when there are fewer than 3 points or no valid plane was found.
pub fn ransac_plane(points: &[[f32; 3]], params: &RansacParams) -> Result<PlaneFit, PipelineError> {
    params.validate()?;
    ransac_plane_validated(points, params)
}

/// [`ransac_plane`] with `params` already validated (the pipeline checks them once).
pub(crate) fn ransac_plane_validated(points: &[[f32; 3]], params: &RansacParams) -> Result<PlaneFit, PipelineError> {
    let n = points.len();
    if n < 3 {
        return Err(PipelineError::NoPlane(format!("{n} points, a plane needs 3")));
    }
    if n > u32::MAX as usize {
        return Err(PipelineError::TooManyPoints(n));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let axis = params.up_axis.map(|a| {
        let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        [a[0] / l, a[1] / l, a[2] / l]
    });
    let cos_tilt = params.max_tilt_deg.to_radians().cos();
    let soa = Soa::new(points);
    let thr = params.distance;

    let log_probability = (1.0 - params.probability).ln();
    let one_over_n = 1.0 / n as f64;
    let max_skip = params.max_iterations.saturating_mul(10);
    let (mut iterations, mut skipped) = (0u32, 0u32);
    let mut k = f64::MAX;
    let mut best: Option<([f32; 4], usize)> = None;
    while let Some(sample) = draw_sample(points, &mut rng) {
        let Some(model) = plane_through(sample) else {
            skipped += 1;
            if skipped < max_skip {
                continue;
            }
            break;
        };
        // A plane outside the prior counts as a trial with no inliers (PCL's perpendicular-plane model).
        let valid = match axis {
            Some(a) => (model[0] * a[0] + model[1] * a[1] + model[2] * a[2]).abs() >= cos_tilt,
            None => true,
        };
        let best_count = best.map_or(0, |b| b.1);
        let count = if valid { soa.count_within(&model, thr, best_count) } else { 0 };
        if count > best_count {
            best = Some((model, count));
            let w = count as f64 * one_over_n;
            let p_outliers = (1.0 - w.powi(3)).clamp(f64::EPSILON, 1.0 - f64::EPSILON);
            k = log_probability / p_outliers.ln();
        }
        iterations += 1;
        if iterations as f64 > k || iterations > params.max_iterations {
            break;
        }
    }
    let Some((mut model, _)) = best else {
        return Err(PipelineError::NoPlane(format!("no valid plane in {iterations} trials over {n} points")));
    };
    let mut inliers = Vec::new();
    soa.select_within(&model, thr, &mut inliers);
    if params.refine && inliers.len() >= 3 {
        // The least-squares refit may tilt out of the prior (facing a wall, the
        // inliers of a barely-valid plane include a strip of the wall): keep the
        // sampled model then, so a wall is never returned as the ground.
        let refined = refit(points, &inliers, model).filter(|r| match axis {
            Some(a) => (r[0] * a[0] + r[1] * a[1] + r[2] * a[2]).abs() >= cos_tilt,
            None => true,
        });
        if let Some(refined) = refined {
            model = refined;
            soa.select_within(&model, thr, &mut inliers);
        }
    }
    Ok(PlaneFit { coefficients: model, inliers, iterations })
}

/// Three distinct random indices whose points span a triangle (PCL `isSampleGood`),
/// retried up to 1000 times like PCL's `max_sample_checks_`.
fn draw_sample<'a>(points: &'a [[f32; 3]], rng: &mut ChaCha8Rng) -> Option<[&'a [f32; 3]; 3]> {
    let n = points.len();
    for _ in 0..1000 {
        let a = rng.gen_range(0..n);
        let b = rng.gen_range(0..n);
        let c = rng.gen_range(0..n);
        if a == b || b == c || a == c {
            continue;
        }
        let s = [&points[a], &points[b], &points[c]];
        if plane_through(s).is_some() {
            return Some(s);
        }
    }
    None
}

/// The plane through three points (unit normal), `None` when they are (nearly) collinear.
fn plane_through(s: [&[f32; 3]; 3]) -> Option<[f32; 4]> {
    let u = [s[1][0] - s[0][0], s[1][1] - s[0][1], s[1][2] - s[0][2]];
    let v = [s[2][0] - s[0][0], s[2][1] - s[0][1], s[2][2] - s[0][2]];
    let c = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    let norm = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
    // Eigen's float dummy_precision, PCL's collinearity threshold.
    if !(norm >= 1e-5) {
        return None;
    }
    let nrm = [c[0] / norm, c[1] / norm, c[2] / norm];
    Some([nrm[0], nrm[1], nrm[2], -(nrm[0] * s[0][0] + nrm[1] * s[0][1] + nrm[2] * s[0][2])])
}

/// Least-squares plane of the inliers: normal = eigenvector of the smallest
/// eigenvalue of their covariance, oriented like `prev`'s normal.
fn refit(points: &[[f32; 3]], inliers: &[u32], prev: [f32; 4]) -> Option<[f32; 4]> {
    let m = inliers.len() as f64;
    let mut c = [0f64; 3];
    for &i in inliers {
        let p = points[i as usize];
        for k in 0..3 {
            c[k] += p[k] as f64;
        }
    }
    let c = [c[0] / m, c[1] / m, c[2] / m];
    let mut cov = Matrix3::<f64>::zeros();
    for &i in inliers {
        let p = points[i as usize];
        let d = [p[0] as f64 - c[0], p[1] as f64 - c[1], p[2] as f64 - c[2]];
        for r in 0..3 {
            for q in r..3 {
                cov[(r, q)] += d[r] * d[q];
            }
        }
    }
    for r in 0..3 {
        for q in 0..r {
            cov[(r, q)] = cov[(q, r)];
        }
    }
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut nrm = [eig.eigenvectors[(0, imin)], eig.eigenvectors[(1, imin)], eig.eigenvectors[(2, imin)]];
    let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
    if !(len.is_finite() && len > 0.0) {
        return None;
    }
    let dot = nrm[0] * prev[0] as f64 + nrm[1] * prev[1] as f64 + nrm[2] * prev[2] as f64;
    let sign = if dot < 0.0 { -1.0 } else { 1.0 } / len;
    nrm = [nrm[0] * sign, nrm[1] * sign, nrm[2] * sign];
    let d = -(nrm[0] * c[0] + nrm[1] * c[1] + nrm[2] * c[2]);
    Some([nrm[0] as f32, nrm[1] as f32, nrm[2] as f32, d as f32])
}

/// The points as three coordinate arrays, so the inlier count vectorises.
struct Soa {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

impl Soa {
    fn new(points: &[[f32; 3]]) -> Soa {
        Soa { x: points.iter().map(|p| p[0]).collect(), y: points.iter().map(|p| p[1]).collect(), z: points.iter().map(|p| p[2]).collect() }
    }

    /// How many points lie within `thr` of plane `m`, exactly when that is
    /// more than `beat`; otherwise some count ≤ `beat` (the count stops once
    /// the points left could not lift it past `beat`: a trial only matters if
    /// it beats the best so far). The loop is compiled for AVX2 where the CPU
    /// has it (twice the lanes), else for the baseline; the same count either
    /// way (no multiply-add contraction in Rust).
    fn count_within(&self, m: &[f32; 4], thr: f32, beat: usize) -> usize {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.count_within_avx2(m, thr, beat) };
        }
        self.count_within_body(m, thr, beat)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn count_within_avx2(&self, m: &[f32; 4], thr: f32, beat: usize) -> usize {
        self.count_within_body(m, thr, beat)
    }

    #[inline(always)]
    fn count_within_body(&self, m: &[f32; 4], thr: f32, beat: usize) -> usize {
        let n = self.x.len();
        // Fixed-width chunks with per-lane counters let the compiler emit SIMD
        // compares on whatever the target has (SSE2 at least); the bound is
        // checked once a block.
        const L: usize = 16;
        const BLOCK: usize = 128 * L;
        let mut count = 0usize;
        let mut start = 0;
        while start < n {
            let end = (start + BLOCK).min(n);
            let whole = start + (end - start) / L * L;
            let mut lanes = [0u32; L];
            let (xs, ys, zs) = (&self.x[start..whole], &self.y[start..whole], &self.z[start..whole]);
            for ((xs, ys), zs) in xs.chunks_exact(L).zip(ys.chunks_exact(L)).zip(zs.chunks_exact(L)) {
                for l in 0..L {
                    let d = (m[0] * xs[l] + m[1] * ys[l] + m[2] * zs[l] + m[3]).abs();
                    lanes[l] += (d < thr) as u32;
                }
            }
            count += lanes.iter().map(|&c| c as usize).sum::<usize>();
            for i in whole..end {
                let d = (m[0] * self.x[i] + m[1] * self.y[i] + m[2] * self.z[i] + m[3]).abs();
                count += (d < thr) as usize;
            }
            start = end;
            if count + (n - start) <= beat {
                break;
            }
        }
        count
    }

    /// The indices of the points within `thr` of plane `m`, ascending. Each
    /// index is written, and the length advanced only for an inlier: no
    /// branch on the data.
    fn select_within(&self, m: &[f32; 4], thr: f32, out: &mut Vec<u32>) {
        out.clear();
        out.resize(self.x.len(), 0);
        let mut len = 0;
        for i in 0..self.x.len() {
            let d = (m[0] * self.x[i] + m[1] * self.y[i] + m[2] * self.z[i] + m[3]).abs();
            out[len] = i as u32;
            len += (d < thr) as usize;
        }
        out.truncate(len);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The dispatched count (AVX2 here) and the baseline loop agree, a count
    /// against a best so far is exact whenever it beats it, and the selection
    /// lists exactly the counted points.
    #[test]
    fn dispatched_and_baseline_counts_agree() {
        let pts: Vec<[f32; 3]> = (0..10_007).map(|i| {
            let (u, v) = ((i % 101) as f32 * 0.01, (i / 101) as f32 * 0.01);
            [u, v, 0.02 * ((i * 7919) % 13) as f32 / 13.0 - 0.01]
        }).collect();
        let soa = Soa::new(&pts);
        let mut sel = Vec::new();
        for m in [[0.0, 0.0, 1.0, 0.0], [0.1, 0.0, 0.995, -0.02], [0.0, 1.0, 0.0, -0.5]] {
            let n = soa.count_within(&m, 0.005, 0);
            assert_eq!(n, soa.count_within_body(&m, 0.005, 0));
            // Against a best so far: exact when beaten, never above the best otherwise.
            for beat in [0, n / 2, n - 1, n, n + 1, pts.len() - 1] {
                let c = soa.count_within(&m, 0.005, beat);
                assert_eq!(c, soa.count_within_body(&m, 0.005, beat));
                assert!(if n > beat { c == n } else { c <= beat }, "{n} {beat} {c}");
            }
            soa.select_within(&m, 0.005, &mut sel);
            assert_eq!(sel.len(), n);
            assert!(sel.windows(2).all(|w| w[0] < w[1]));
            assert!(sel.iter().all(|&i| { let p = pts[i as usize]; (m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3]).abs() < 0.005 }));
            assert!(n > 100 && n < pts.len(), "{n}");
        }
    }

    #[test]
    fn no_ground_prior_is_writable_in_a_params_file() {
        let parse = |t: &str| toml::from_str::<RansacParams>(t);
        assert_eq!(parse("up_axis = \"none\"").unwrap().up_axis, None);
        assert_eq!(parse("up_axis = [0.0, -1.0, 0.0]").unwrap().up_axis, Some([0.0, -1.0, 0.0]));
        assert_eq!(parse("").unwrap().up_axis, RansacParams::default().up_axis);
        let e = parse("up_axis = \"sideways\"").unwrap_err().to_string();
        assert!(e.contains("sideways") && e.contains("none"), "{e}");
        // And back: the value a file would need to say it.
        let text = toml::to_string(&RansacParams { up_axis: None, ..Default::default() }).unwrap();
        assert!(text.contains("up_axis = \"none\""), "{text}");
    }

    /// A tilted 1×1 m plane z = 0.1x + 0.5 on a 2 cm grid plus a box of clutter above it.
    fn scene() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for i in 0..50 {
            for j in 0..50 {
                let (x, y) = (i as f32 * 0.02, j as f32 * 0.02);
                pts.push([x, y, 0.1 * x + 0.5]);
            }
        }
        for i in 0..10 {
            for j in 0..10 {
                for k in 0..10 {
                    pts.push([0.3 + i as f32 * 0.02, 0.3 + j as f32 * 0.02, 0.8 + k as f32 * 0.02]);
                }
            }
        }
        pts
    }

    #[test]
    fn finds_the_plane_and_its_inliers() {
        let pts = scene();
        let fit = ransac_plane(&pts, &RansacParams { up_axis: None, ..Default::default() }).unwrap();
        let want = {
            let l = (0.01f32 + 1.0).sqrt();
            [-0.1 / l, 0.0, 1.0 / l, -0.5 / l]
        };
        let s = fit.coefficients[2].signum();
        for k in 0..4 {
            assert!((fit.coefficients[k] * s - want[k]).abs() < 1e-4, "{:?} vs {want:?}", fit.coefficients);
        }
        assert_eq!(fit.inliers.len(), 2500);
        assert!(fit.inliers.iter().all(|&i| i < 2500));
    }

    #[test]
    fn axis_prior_rejects_walls() {
        // A big wall x = 0 and a smaller floor z = 0: without a prior RANSAC takes the wall.
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                pts.push([0.0, i as f32 * 0.02, j as f32 * 0.02 + 0.1]);
            }
        }
        for i in 0..40 {
            for j in 0..40 {
                pts.push([0.1 + i as f32 * 0.02, j as f32 * 0.02, 0.0]);
            }
        }
        let free = ransac_plane(&pts, &RansacParams { up_axis: None, ..Default::default() }).unwrap();
        assert!(free.coefficients[0].abs() > 0.99, "{:?}", free.coefficients);
        let floor = ransac_plane(&pts, &RansacParams::default()).unwrap();
        assert!(floor.coefficients[2].abs() > 0.99, "{:?}", floor.coefficients);
        assert_eq!(floor.inliers.len(), 1600);
    }

    #[test]
    fn refit_never_leaves_the_prior() {
        // Facing a wall with a little floor in front of it (the rover's view up
        // close): whatever the draw, the returned plane keeps within the prior.
        let mut pts = Vec::new();
        for i in 0..80 {
            for j in 0..60 {
                pts.push([1.0, -0.8 + i as f32 * 0.02, j as f32 * 0.02]);
            }
        }
        for i in 0..15 {
            for j in 0..40 {
                pts.push([0.9 - i as f32 * 0.02, -0.4 + j as f32 * 0.02, 0.0]);
            }
        }
        let cos_tilt = RansacParams::default().max_tilt_deg.to_radians().cos();
        let mut found = 0;
        for seed in 0..40 {
            // No plane at all is a fine answer (no ground seen); a tilted one is not.
            if let Ok(fit) = ransac_plane(&pts, &RansacParams { seed, distance: 0.05, ..Default::default() }) {
                assert!(fit.coefficients[2].abs() >= cos_tilt, "seed {seed}: {:?}", fit.coefficients);
                found += 1;
            }
        }
        assert!(found >= 20, "the floor was found on only {found} of 40 seeds");
    }

    #[test]
    fn same_seed_same_plane() {
        let pts = scene();
        let p = RansacParams { seed: 7, up_axis: None, refine: false, ..Default::default() };
        assert_eq!(ransac_plane(&pts, &p).unwrap(), ransac_plane(&pts, &p).unwrap());
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(matches!(ransac_plane(&[[0.0; 3]; 2], &RansacParams::default()), Err(PipelineError::NoPlane(_))));
        let line: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert!(matches!(ransac_plane(&line, &RansacParams::default()), Err(PipelineError::NoPlane(_))));
        let e = RansacParams { max_iterations: 0, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("max_iterations"), "{e}");
        assert!(RansacParams { distance: -1.0, ..Default::default() }.validate().is_err());
        assert!(RansacParams { up_axis: Some([0.0; 3]), ..Default::default() }.validate().is_err());
    }
}
