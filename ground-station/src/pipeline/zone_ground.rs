//! Zone-wise ground segmentation in the rover frame: the ground as a patchwork
//! of planes, one per zone of a grid, each fitted robustly and kept continuous
//! with its neighbours (after Patchwork / Patchwork++'s region-wise ground
//! fitting, Lim et al. 2021 / Lee et al. 2022, in a Cartesian grid that suits a
//! forward-looking depth camera).
//!
//! One plane cannot hold a ramp, a hill or the camera's own pitch over a bump,
//! and RANSAC may take the biggest slope or the floor below a drop-off for
//! "the" ground. Here the ground grows outwards from under the rover, where the
//! mount puts it (z = 0, seeded within `seed_height_m`):
//!
//! 1. The voxels are bucketed into square zones of `zone_m`; zones are visited
//!    nearest first.
//! 2. Each zone's ground is predicted from the planes of its ground neighbours
//!    (evaluated at its centre), or from the mount's plane near the rover.
//! 3. Candidates are the zone's points within a band of the prediction; a small
//!    RANSAC (the prediction itself is the first hypothesis) picks the plane
//!    with most inliers, refined by least squares.
//! 4. The zone is ground if that plane is no steeper than `max_slope_deg` and
//!    meets its neighbours within `max_step_m` at their shared edges. If the
//!    best plane breaks away (a kerb top, a box top, a ditch floor), the points
//!    that continue the prediction are tried instead; if they are too few the
//!    zone is not ground.
//! 5. A zone with no ground beside it, only across a gap (ground hidden past a
//!    crest), is ground if its own plane, followed back towards the rover,
//!    meets the last ground seen on the way there.
//! 6. A second sweep retries the zones that failed before a neighbour became ground.
//!
//! Seeds near the rover are first sought within a step of z = 0, and only if
//! none is found within `seed_height_m` (the camera pitched over a bump).
//!
//! A point is ground if its zone is and it lies within the range-dependent
//! tolerance `distance_m + distance_per_m2·r²` of the zone's plane (stereo
//! depth error grows with the square of range). Heights of all points are
//! measured from their zone's plane (fitted or predicted), so an obstacle on a
//! slope is as tall as it is, and a ditch's floor lies below the ground.

use serde::{Deserialize, Serialize};

use super::PipelineError;

/// Parameters of [`zone_ground`]. Defaults suit a D435 on a small rover.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZoneGroundParams {
    /// Edge of a square zone (m).
    pub zone_m: f32,
    /// Zones cover `x` in `0..range_m` and `y` in `-range_m..range_m` (m); points
    /// outside are never ground.
    pub range_m: f32,
    /// Ground tolerance at the sensor (m) and its growth with the square of the range (1/m).
    pub distance_m: f32,
    pub distance_per_m2: f32,
    /// Steepest ground the rover climbs or descends (deg): steeper zones are not ground.
    pub max_slope_deg: f32,
    /// Largest step between neighbouring zones' planes that is still one ground (m).
    pub max_step_m: f32,
    /// Near the rover, with no ground zone beside it yet, the ground is sought
    /// within this of the mount's plane z = 0 (m): it absorbs the camera's
    /// pitch and roll over bumps and ramps.
    pub seed_height_m: f32,
    /// Zones whose centre is nearer than this may start from the mount's plane (m).
    pub seed_range_m: f32,
    /// Fewest inliers a zone's plane needs (points, voxels in the pipeline).
    pub min_points: usize,
    /// RANSAC hypotheses per zone, besides the prediction.
    pub hypotheses: u32,
}

impl Default for ZoneGroundParams {
    fn default() -> Self {
        ZoneGroundParams {
            zone_m: 0.5,
            range_m: 5.0,
            distance_m: 0.025,
            distance_per_m2: 0.002,
            max_slope_deg: 25.0,
            max_step_m: 0.05,
            seed_height_m: 0.15,
            seed_range_m: 1.5,
            min_points: 6,
            hypotheses: 16,
        }
    }
}

impl ZoneGroundParams {
    /// Checks every value (errors name the parameter as `zones.<field>`).
    pub fn validate(&self) -> Result<(), PipelineError> {
        let positive = [
            ("zones.zone_m", self.zone_m),
            ("zones.range_m", self.range_m),
            ("zones.distance_m", self.distance_m),
            ("zones.max_step_m", self.max_step_m),
            ("zones.seed_height_m", self.seed_height_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(PipelineError::param(name, format!("must be > 0 and finite, got {v}")));
            }
        }
        if !(self.distance_per_m2.is_finite() && self.distance_per_m2 >= 0.0) {
            return Err(PipelineError::param("zones.distance_per_m2", format!("must be >= 0 and finite, got {}", self.distance_per_m2)));
        }
        if !(self.seed_range_m.is_finite() && self.seed_range_m >= 0.0) {
            return Err(PipelineError::param("zones.seed_range_m", format!("must be >= 0 and finite, got {}", self.seed_range_m)));
        }
        if !(self.max_slope_deg > 0.0 && self.max_slope_deg < 80.0) {
            return Err(PipelineError::param("zones.max_slope_deg", format!("must be in (0, 80), got {}", self.max_slope_deg)));
        }
        if self.range_m / self.zone_m > 200.0 {
            return Err(PipelineError::param("zones.zone_m", format!("{} m zones over {} m make too many zones", self.zone_m, self.range_m)));
        }
        if self.min_points < 3 {
            return Err(PipelineError::param("zones.min_points", format!("must be at least 3, got {}", self.min_points)));
        }
        Ok(())
    }
}

/// What a zone's fit found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZoneState {
    /// No points fell in the zone.
    Unseen,
    /// The zone's points hold a ground plane continuous with its neighbours.
    Ground,
    /// Points, but no ground among them (a wall, a kerb top, a ditch floor, a steep slope).
    NotGround,
}

/// One zone: its plane `z = a·x + b·y + c` (fitted if ground, else the
/// prediction from its neighbours or the mount's plane) and what the fit found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Zone {
    pub plane: [f32; 3],
    pub state: ZoneState,
    pub inliers: u32,
    /// Points that fell in the zone.
    pub points: u32,
}

impl Zone {
    fn z(&self, x: f32, y: f32) -> f32 {
        self.plane[0] * x + self.plane[1] * y + self.plane[2]
    }
}

/// The ground as zones: where it is, and how high each point stands above it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ZoneMap {
    zone_m: f32,
    range_m: f32,
    nx: usize,
    ny: usize,
    distance_m: f32,
    distance_per_m2: f32,
    min_points: u32,
    max_step_m: f32,
    zones: Vec<Zone>,
}

impl ZoneMap {
    fn reset(&mut self, p: &ZoneGroundParams) {
        self.zone_m = p.zone_m;
        self.range_m = p.range_m;
        self.nx = (p.range_m / p.zone_m).ceil() as usize;
        self.ny = 2 * self.nx;
        self.distance_m = p.distance_m;
        self.distance_per_m2 = p.distance_per_m2;
        self.zones.clear();
        self.min_points = p.min_points as u32;
        self.max_step_m = p.max_step_m;
        self.zones.resize(self.nx * self.ny, Zone { plane: [0.0; 3], state: ZoneState::Unseen, inliers: 0, points: 0 });
    }

    /// Index of the zone holding (x, y), if inside the grid.
    pub fn index(&self, x: f32, y: f32) -> Option<usize> {
        let i = (x / self.zone_m).floor();
        let j = ((y + self.range_m) / self.zone_m).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny).then(|| i as usize * self.ny + j as usize)
    }

    /// Centre of zone `k` (rover frame x, y).
    pub fn centre(&self, k: usize) -> [f32; 2] {
        let (i, j) = (k / self.ny, k % self.ny);
        [(i as f32 + 0.5) * self.zone_m, (j as f32 + 0.5) * self.zone_m - self.range_m]
    }

    pub fn zones(&self) -> &[Zone] {
        &self.zones
    }

    /// Ground tolerance at `p` (grows with the square of the range).
    pub fn tolerance(&self, p: &[f32; 3]) -> f32 {
        self.distance_m + self.distance_per_m2 * (p[0] * p[0] + p[1] * p[1])
    }

    /// Height of `p` above the ground under it (z outside the grid).
    pub fn height(&self, p: &[f32; 3]) -> f32 {
        match self.index(p[0], p[1]) {
            Some(k) => p[2] - self.zones[k].z(p[0], p[1]),
            None => p[2],
        }
    }

    /// Whether `p` lies on ground.
    pub fn is_ground(&self, p: &[f32; 3]) -> bool {
        self.index(p[0], p[1])
            .is_some_and(|k| self.zones[k].state == ZoneState::Ground && (p[2] - self.zones[k].z(p[0], p[1])).abs() <= self.tolerance(p))
    }

    /// Whether `p` lies more than `max_step_m` below the ground, in a zone with
    /// enough points to say so (a few points beyond a crest, seen at a grazing
    /// angle before the slope behind it, are no sign of a hole).
    pub fn is_below_ground(&self, p: &[f32; 3]) -> bool {
        self.index(p[0], p[1]).is_some_and(|k| {
            let z = &self.zones[k];
            z.points >= self.min_points && p[2] - z.z(p[0], p[1]) < -self.max_step_m
        })
    }

    /// Zones that hold ground.
    pub fn ground_zones(&self) -> usize {
        self.zones.iter().filter(|z| z.state == ZoneState::Ground).count()
    }
}

/// Buffers of [`zone_ground`], kept between frames.
#[derive(Debug, Default)]
pub struct ZoneScratch {
    start: Vec<u32>,
    sorted: Vec<u32>,
    zone_of: Vec<u32>,
    visit: Vec<u32>,
    candidates: Vec<[f32; 3]>,
    inliers: Vec<[f32; 3]>,
}

const OUTSIDE: u32 = u32::MAX;

/// Fits the zones to `points` (rover frame) into `map` and marks each point
/// ground or not in `is_ground`. Parameters must be validated.
pub fn zone_ground_validated(points: &[[f32; 3]], p: &ZoneGroundParams, scratch: &mut ZoneScratch, map: &mut ZoneMap, is_ground: &mut Vec<bool>) {
    map.reset(p);
    let nz = map.zones.len();
    // Bucket the points by zone (counting sort).
    let s = scratch;
    s.zone_of.clear();
    s.zone_of.extend(points.iter().map(|q| map.index(q[0], q[1]).map_or(OUTSIDE, |k| k as u32)));
    s.start.clear();
    s.start.resize(nz + 1, 0);
    for &k in &s.zone_of {
        if k != OUTSIDE {
            s.start[k as usize + 1] += 1;
        }
    }
    for k in 0..nz {
        s.start[k + 1] += s.start[k];
    }
    s.sorted.clear();
    s.sorted.resize(s.start[nz] as usize, 0);
    let mut fill = s.start.clone();
    for (i, &k) in s.zone_of.iter().enumerate() {
        if k != OUTSIDE {
            s.sorted[fill[k as usize] as usize] = i as u32;
            fill[k as usize] += 1;
        }
    }
    // Nearest zones first: the ground grows outwards from under the rover.
    s.visit.clear();
    s.visit.extend(0..nz as u32);
    let d2 = |k: u32| {
        let c = map.centre(k as usize);
        c[0] * c[0] + c[1] * c[1]
    };
    s.visit.sort_by(|&a, &b| d2(a).total_cmp(&d2(b)));
    let max_grade = p.max_slope_deg.to_radians().tan();
    // Seeds first only where the mount puts the ground (within a step of z = 0):
    // a box or kerb top near the rover must not start the ground. Only if that
    // finds none (the camera pitched over a bump) are seeds sought within
    // `seed_height_m`.
    for seed_band in [p.max_step_m + p.distance_m, p.seed_height_m] {
        if seed_band < p.seed_height_m || map.ground_zones() == 0 {
            for z in map.zones.iter_mut() {
                *z = Zone { plane: [0.0; 3], state: ZoneState::Unseen, inliers: 0, points: 0 };
            }
        } else {
            break;
        }
        // A second sweep retries zones that failed before a neighbour became ground.
        for (pass, vi) in (0..2).flat_map(|pass| (0..nz).map(move |vi| (pass, vi))) {
            let k = s.visit[vi] as usize;
            if let Some(zone) = fit_zone(k, pass, map, s, points, p, seed_band, max_grade) {
                map.zones[k] = zone;
            }
        }
    }
    is_ground.clear();
    is_ground.extend(points.iter().zip(&s.zone_of).map(|(q, &k)| {
        k != OUTSIDE && {
            let z = &map.zones[k as usize];
            z.state == ZoneState::Ground && (q[2] - z.z(q[0], q[1])).abs() <= map.tolerance(q)
        }
    }));
}

/// Fits zone `k` (seeds within `seed_band` of z = 0): the zone it becomes, or
/// `None` to leave it as it is (the second sweep, `pass` 1, retries only zones
/// that failed before a neighbour became ground).
#[allow(clippy::too_many_arguments)]
fn fit_zone(k: usize, pass: usize, map: &ZoneMap, s: &mut ZoneScratch, points: &[[f32; 3]], p: &ZoneGroundParams, seed_band: f32, max_grade: f32) -> Option<Zone> {
    let ZoneScratch { sorted, start, candidates, inliers, .. } = s;
    let (nx, ny) = (map.nx as i64, map.ny as i64);
    let before = map.zones[k].state;
    let c = map.centre(k);
    let (i, j) = ((k / map.ny) as i64, (k % map.ny) as i64);
    // Prediction: the mean of the ground neighbours' planes (8-neighbourhood, else 5×5).
    let mut neigh: [(usize, [f32; 2]); 24] = [(0, [0.0; 2]); 24];
    let mut n_neigh = 0;
    let mut ring_found = 0;
    for ring in 1..=2i64 {
        for di in -ring..=ring {
            for dj in -ring..=ring {
                if di.abs().max(dj.abs()) != ring {
                    continue;
                }
                let (a, b) = (i + di, j + dj);
                if a < 0 || b < 0 || a >= nx || b >= ny {
                    continue;
                }
                let kk = (a * ny + b) as usize;
                if map.zones[kk].state == ZoneState::Ground {
                    let cn = map.centre(kk);
                    neigh[n_neigh] = (kk, [(c[0] + cn[0]) / 2.0, (c[1] + cn[1]) / 2.0]);
                    n_neigh += 1;
                }
            }
        }
        if n_neigh > 0 {
            ring_found = ring;
            break;
        }
    }
    if pass == 1 && (ring_found != 1 || before != ZoneState::NotGround) {
        return None;
    }
    let neigh = &neigh[..n_neigh];
    let centre_range = c[0].hypot(c[1]);
    let seed = neigh.is_empty();
    let pred = if seed {
        [0.0, 0.0, 0.0]
    } else {
        let mut acc = [0.0f32; 3];
        for (kk, _) in neigh {
            for (a, v) in acc.iter_mut().zip(map.zones[*kk].plane) {
                *a += v;
            }
        }
        acc.map(|v| v / neigh.len() as f32)
    };
    let members = &sorted[start[k] as usize..start[k + 1] as usize];
    let pred_zone = Zone { plane: pred, state: ZoneState::NotGround, inliers: 0, points: members.len() as u32 };
    let pred_zone = Zone { state: if members.is_empty() { ZoneState::Unseen } else { ZoneState::NotGround }, ..pred_zone };
    if members.len() < p.min_points {
        return Some(pred_zone);
    }
    let tol = map.distance_m + map.distance_per_m2 * centre_range * centre_range;
    let mut fit = None;
    if ring_found == 1 || (seed && centre_range <= p.seed_range_m) {
        // Beside the ground (or, near the rover, where the mount puts it): the plane
        // among the points near the prediction that meets its neighbours.
        let band = if seed { seed_band } else { p.max_step_m + p.zone_m * max_grade + tol };
        candidates.clear();
        candidates.extend(members.iter().map(|&m| points[m as usize]).filter(|q| (q[2] - pred_zone.z(q[0], q[1])).abs() <= band));
        if candidates.len() >= p.min_points {
            // Continuity: the plane meets each ground neighbour at their shared edge (or,
            // for a seed, passes within seed_height_m of the mount's plane at the centre).
            let step_tol = p.max_step_m + 0.25 * tol;
            let continuous = |pl: &[f32; 3]| {
                let z = |q: [f32; 2]| pl[0] * q[0] + pl[1] * q[1] + pl[2];
                if pl[0].hypot(pl[1]) > max_grade {
                    return false;
                }
                if seed {
                    return z(c).abs() <= seed_band;
                }
                let err: f32 = neigh.iter().map(|(kk, m)| (z(*m) - map.zones[*kk].z(m[0], m[1])).abs()).sum::<f32>() / neigh.len() as f32;
                err <= step_tol
            };
            let best = ransac_zone(&candidates, pred, tol, max_grade, p.hypotheses, k as u64);
            fit = refine(&candidates, best, tol, inliers).filter(|(pl, _)| continuous(pl));
            if fit.is_none() {
                // The best plane broke away (a kerb or box top, a ditch floor, or the foot
                // of a wall tilting the fit): the points that continue the prediction,
                // with its tilt, are the ground if there are enough of them.
                fit = continuation(&candidates, pred, tol).filter(|(pl, _)| continuous(pl));
            }
        }
    }
    if fit.is_none() && ring_found != 1 && !(seed && centre_range <= p.seed_range_m) {
        // Across a gap in the view, no ground beside it (ground hidden behind a
        // crest): the zone's own best plane is ground if, followed back
        // towards the rover, it meets the last ground seen on the way there. A
        // plateau past a ramp's crest does; a ditch's or a drop-off's floor, a
        // kerb or a box top does not.
        candidates.clear();
        candidates.extend(members.iter().map(|&m| points[m as usize]));
        let best = ransac_zone(&candidates, pred, tol, max_grade, p.hypotheses, k as u64 ^ 0x5bd1);
        if let Some((pl, n)) = refine(&candidates, best, tol, inliers).filter(|(pl, _)| pl[0].hypot(pl[1]) <= max_grade) {
            if let Some(e) = last_ground_before(map, sorted, start, points, c) {
                let gap_tol = p.max_step_m + map.distance_m + map.distance_per_m2 * (e[0] * e[0] + e[1] * e[1]);
                if (pl[0] * e[0] + pl[1] * e[1] + pl[2] - e[2]).abs() <= gap_tol {
                    fit = Some((pl, n));
                }
            }
        }
    }
    Some(match fit.filter(|(_, n)| *n >= p.min_points) {
        Some((pl, n)) => Zone { plane: pl, state: ZoneState::Ground, inliers: n as u32, ..pred_zone },
        None => pred_zone,
    })
}

/// The farthest ground point seen on the way from the rover towards `c`
/// (within a few degrees of its bearing, nearer than its zone), if any.
fn last_ground_before(map: &ZoneMap, sorted: &[u32], start: &[u32], points: &[[f32; 3]], c: [f32; 2]) -> Option<[f32; 3]> {
    let (bearing, range) = (c[1].atan2(c[0]), c[0].hypot(c[1]));
    let near = range - map.zone_m * std::f32::consts::FRAC_1_SQRT_2;
    let width = 4f32.to_radians();
    let mut best: Option<(f32, [f32; 3])> = None;
    for (kk, z) in map.zones.iter().enumerate() {
        let cz = map.centre(kk);
        let (zr, zb) = (cz[0].hypot(cz[1]), cz[1].atan2(cz[0]));
        // Only ground zones on the way (their half-diagonal subtends this much seen from the rover).
        if z.state != ZoneState::Ground || zr >= range || (zb - bearing).abs() > width + (map.zone_m / zr.max(map.zone_m)) {
            continue;
        }
        for &m in &sorted[start[kk] as usize..start[kk + 1] as usize] {
            let q = points[m as usize];
            let r = q[0].hypot(q[1]);
            if r < near && (q[1].atan2(q[0]) - bearing).abs() <= width && (q[2] - z.z(q[0], q[1])).abs() <= map.tolerance(&q) && best.is_none_or(|(br, _)| r > br) {
                best = Some((r, q));
            }
        }
    }
    best.map(|(_, q)| q)
}

/// Fits the zones with fresh buffers (validates `p` first).
pub fn zone_ground(points: &[[f32; 3]], p: &ZoneGroundParams) -> Result<(ZoneMap, Vec<bool>), PipelineError> {
    p.validate()?;
    let (mut map, mut is_ground) = (ZoneMap::default(), Vec::new());
    zone_ground_validated(points, p, &mut ZoneScratch::default(), &mut map, &mut is_ground);
    Ok((map, is_ground))
}

/// The prediction moved by the mean residual of the points within `tol` of it, and their count.
fn continuation(points: &[[f32; 3]], pred: [f32; 3], tol: f32) -> Option<([f32; 3], usize)> {
    let (mut sum, mut n) = (0f32, 0usize);
    for q in points {
        let r = q[2] - pred[0] * q[0] - pred[1] * q[1] - pred[2];
        if r.abs() <= tol {
            sum += r;
            n += 1;
        }
    }
    (n > 0).then(|| ([pred[0], pred[1], pred[2] + sum / n as f32], n))
}

fn count_within(points: &[[f32; 3]], pl: [f32; 3], tol: f32) -> usize {
    points.iter().filter(|q| (q[2] - pl[0] * q[0] - pl[1] * q[1] - pl[2]).abs() <= tol).count()
}

/// The plane with most inliers among the prediction and `hypotheses` planes
/// through three candidates (a fixed xorshift sequence per zone: deterministic).
fn ransac_zone(points: &[[f32; 3]], pred: [f32; 3], tol: f32, max_grade: f32, hypotheses: u32, seed: u64) -> [f32; 3] {
    let mut best = (count_within(points, pred, tol), pred);
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = |n: usize| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % n as u64) as usize
    };
    for _ in 0..hypotheses {
        let (a, b, c) = (points[next(points.len())], points[next(points.len())], points[next(points.len())]);
        let Some(pl) = plane_through(a, b, c) else { continue };
        if pl[0].hypot(pl[1]) > max_grade {
            continue;
        }
        let n = count_within(points, pl, tol);
        if n > best.0 {
            best = (n, pl);
        }
    }
    best.1
}

/// `z = a·x + b·y + c` through three points; `None` if they are (nearly) collinear in x, y.
fn plane_through(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> Option<[f32; 3]> {
    let (u, v) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
    let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    if n[2].abs() < 1e-4 {
        return None;
    }
    let (pa, pb) = (-n[0] / n[2], -n[1] / n[2]);
    Some([pa, pb, a[2] - pa * a[0] - pb * a[1]])
}

/// Least squares `z = a·x + b·y + c` over the points within `tol` of `pl`;
/// `None` when they are too few or degenerate. Returns the plane and its inlier count.
fn refine(points: &[[f32; 3]], pl: [f32; 3], tol: f32, inliers: &mut Vec<[f32; 3]>) -> Option<([f32; 3], usize)> {
    inliers.clear();
    inliers.extend(points.iter().filter(|q| (q[2] - pl[0] * q[0] - pl[1] * q[1] - pl[2]).abs() <= tol));
    if inliers.len() < 3 {
        return None;
    }
    // Centred normal equations (f64: the sums of squares of a few hundred points).
    let n = inliers.len() as f64;
    let m = inliers.iter().fold([0f64; 3], |a, q| [a[0] + q[0] as f64, a[1] + q[1] as f64, a[2] + q[2] as f64]).map(|v| v / n);
    let (mut sxx, mut sxy, mut syy, mut sxz, mut syz) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for q in inliers.iter() {
        let (x, y, z) = (q[0] as f64 - m[0], q[1] as f64 - m[1], q[2] as f64 - m[2]);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        sxz += x * z;
        syz += y * z;
    }
    let det = sxx * syy - sxy * sxy;
    let (a, b) = if det.abs() > 1e-9 * (sxx + syy).max(1e-12).powi(2) {
        ((sxz * syy - syz * sxy) / det, (syz * sxx - sxz * sxy) / det)
    } else {
        // The points lie along a line: keep the given plane's tilt, fit only the height.
        (pl[0] as f64, pl[1] as f64)
    };
    let c = m[2] - a * m[0] - b * m[1];
    let fitted = [a as f32, b as f32, c as f32];
    let count = count_within(inliers, fitted, tol);
    Some((fitted, count))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid of points over x in 0.5..4, y in -2..2 every 5 cm, at height `h(x, y)`.
    fn surface(h: impl Fn(f32, f32) -> Option<f32>) -> Vec<[f32; 3]> {
        let mut v = Vec::new();
        for i in 0..70 {
            for j in 0..80 {
                let (x, y) = (0.5 + i as f32 * 0.05, -2.0 + j as f32 * 0.05);
                if let Some(z) = h(x, y) {
                    v.push([x, y, z]);
                }
            }
        }
        v
    }

    fn run(points: &[[f32; 3]]) -> (ZoneMap, Vec<bool>) {
        zone_ground(points, &ZoneGroundParams::default()).unwrap()
    }

    fn share(points: &[[f32; 3]], g: &[bool], f: impl Fn(&[f32; 3]) -> bool) -> f32 {
        let sel: Vec<bool> = points.iter().zip(g).filter(|(q, _)| f(q)).map(|(_, &g)| g).collect();
        sel.iter().filter(|&&g| g).count() as f32 / sel.len().max(1) as f32
    }

    #[test]
    fn flat_floor_is_ground() {
        let pts = surface(|_, _| Some(0.0));
        let (map, g) = run(&pts);
        assert!(g.iter().all(|&g| g));
        assert!(map.ground_zones() >= 50);
        assert!(map.height(&[2.0, 0.3, 0.2]).abs() - 0.2 < 1e-4);
    }

    #[test]
    fn ramps_hills_and_a_pitched_camera_are_ground() {
        // 20° up from x = 1.5, a cosine hill, and the whole floor seen 6° nose-up.
        let up20 = |x: f32, _| Some(((x - 1.5).max(0.0)).min(1.2) * 20f32.to_radians().tan());
        let hill = |x: f32, y: f32| {
            let d = ((x - 2.5).powi(2) + y * y).sqrt();
            Some(if d < 1.5 { 0.25 * 0.5 * (1.0 + (std::f32::consts::PI * d / 1.5).cos()) } else { 0.0 })
        };
        let pitched = |x: f32, _| Some(x * 6f32.to_radians().tan());
        let down20 = |x: f32, _| Some(-((x - 1.5).max(0.0)).min(1.2) * 20f32.to_radians().tan());
        for (name, pts) in [("up20", surface(up20)), ("hill", surface(hill)), ("pitched", surface(pitched)), ("down20", surface(down20))] {
            let (_, g) = run(&pts);
            let s = share(&pts, &g, |_| true);
            assert!(s > 0.99, "{name}: only {s} of the surface is ground");
        }
    }

    #[test]
    fn boxes_kerbs_ditches_and_steep_slopes_are_not_ground() {
        // A 10 cm box standing on the floor: its top is not ground, the floor round it is.
        let mut pts = surface(|x, y| Some(if (2.0..2.3).contains(&x) && (-0.25..0.25).contains(&y) { 0.1 } else { 0.0 }));
        let (_, g) = run(&pts);
        assert_eq!(share(&pts, &g, |q| q[2] > 0.05), 0.0, "box top");
        assert!(share(&pts, &g, |q| q[2] == 0.0) > 0.99);
        // A 12 cm kerb top and a 0.3 m ditch floor.
        pts = surface(|x, y| {
            Some(if (2.5..3.5).contains(&x) && y < 0.9 {
                0.12
            } else if (1.2..1.8).contains(&x) && y > -0.5 {
                -0.3
            } else {
                0.0
            })
        });
        let (map, g) = run(&pts);
        assert_eq!(share(&pts, &g, |q| q[2] > 0.1), 0.0, "kerb top");
        assert_eq!(share(&pts, &g, |q| q[2] < -0.2), 0.0, "ditch floor");
        assert!(share(&pts, &g, |q| q[2] == 0.0) > 0.97);
        assert!((map.height(&[1.5, 0.0, -0.3]) + 0.3).abs() < 0.02, "the ditch floor is 0.3 m below the ground");
        // 40° is steeper than the rover climbs.
        pts = surface(|x, _| Some((x - 2.0).max(0.0) * 40f32.to_radians().tan()));
        let (_, g) = run(&pts);
        assert!(share(&pts, &g, |q| q[0] > 2.6) < 0.05);
        assert!(share(&pts, &g, |q| q[0] < 1.9) > 0.99);
    }

    /// Seen from a rover pitched up a ramp, the plateau past the crest falls away
    /// and appears only beyond a gap: ground. A floor a metre down past a ledge: not.
    #[test]
    fn beyond_a_gap_a_slope_that_meets_the_last_ground_is_ground_and_a_drop_is_not() {
        let grade = 20f32.to_radians().tan();
        let crest = surface(|x, _| if x < 1.0 { Some(0.0) } else if x < 1.8 { None } else { Some(-(x - 1.0) * grade) });
        let (_, g) = run(&crest);
        assert!(share(&crest, &g, |q| q[0] > 1.8) > 0.95, "the plateau: {}", share(&crest, &g, |q| q[0] > 1.8));
        let ledge = surface(|x, _| if x < 1.0 { Some(0.0) } else if x < 1.8 { None } else { Some(-1.0) });
        let (map, g) = run(&ledge);
        assert_eq!(share(&ledge, &g, |q| q[0] > 1.8), 0.0, "the floor below the ledge");
        assert!(map.is_below_ground(&[2.5, 0.0, -1.0]));
    }

    #[test]
    fn bad_parameters_are_named() {
        let cases: [(fn(&mut ZoneGroundParams), &str); 5] = [
            (|p| p.zone_m = 0.0, "zones.zone_m"),
            (|p| p.max_slope_deg = 90.0, "zones.max_slope_deg"),
            (|p| p.distance_per_m2 = -1.0, "zones.distance_per_m2"),
            (|p| p.min_points = 2, "zones.min_points"),
            (|p| p.zone_m = 0.001, "zones.zone_m"),
        ];
        for (edit, name) in cases {
            let mut p = ZoneGroundParams::default();
            edit(&mut p);
            let e = zone_ground(&[[1.0, 0.0, 0.0]], &p).unwrap_err();
            assert!(matches!(&e, PipelineError::Param { name: n, .. } if *n == name), "{name}: {e}");
        }
    }
}
