//! Voxel-grid down-sampling with PCL `VoxelGrid` semantics: one centroid per
//! occupied voxel, voxel boundaries at `floor(p / leaf)`, output sorted by the
//! linear voxel index computed from the input's bounding box.

use serde::{Deserialize, Serialize};

#[cfg(target_arch = "x86_64")]
mod runs_avx2;

use super::pass_through::{keep, pass_through, Bounds, PassThroughParams};
use super::PipelineError;

/// Parameters of [`voxel_grid`].
///
/// The default 5 cm leaf keeps a 0.1 m obstacle (≥ 2 voxels across) while
/// cutting a 848×480 D435 frame to a few thousand points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoxelGridParams {
    /// Edge of a cubic voxel (m). Must be finite and > 0.
    pub leaf: f32,
    /// Voxels with fewer points are dropped (PCL `setMinimumPointsNumberPerVoxel`; 0 or 1 keeps all).
    pub min_points_per_voxel: u32,
}

impl Default for VoxelGridParams {
    fn default() -> Self {
        VoxelGridParams { leaf: 0.05, min_points_per_voxel: 0 }
    }
}

impl VoxelGridParams {
    /// Checks that the leaf is a positive finite size.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if !(self.leaf.is_finite() && self.leaf > 0.0) {
            return Err(PipelineError::param("voxel.leaf", format!("leaf size must be > 0 and finite, got {}", self.leaf)));
        }
        Ok(())
    }
}

/// Reusable buffers of the voxel grid (keeps per-frame allocation near zero).
#[derive(Debug, Default)]
pub struct VoxelScratch {
    keys: Vec<u64>,
    tmp: Vec<u64>,
    wide: Vec<(u64, u32)>,
    passed: Vec<[f32; 3]>,
    parts: Parts,
    /// The second half's parts when two threads accumulate.
    parts2: Parts,
}

/// x, y, z sums of some points of one voxel, and how many.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C, align(16))]
struct Sums {
    xyz: [f32; 3],
    count: u32,
}

impl Sums {
    #[inline(always)]
    fn add(&mut self, o: &Sums) {
        *self = self.plus(o);
    }

    /// `self + o`; on x86-64 in one SSE register, so that a [`Parts`] cache slot
    /// is written by one 16-byte store (the next read of the slot, often soon
    /// after, then gets it forwarded; three narrower stores would stall it).
    #[inline(always)]
    fn plus(&self, o: &Sums) -> Sums {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: SSE2 is part of x86-64; `Sums` is 16 bytes, 16-aligned.
        unsafe {
            use std::arch::x86_64::*;
            let (a, b) = (_mm_load_ps(self as *const Sums as *const f32), _mm_load_ps(o as *const Sums as *const f32));
            // The count lane is left out of the float add: as a float it is a
            // denormal, which some CPUs add slowly.
            let count_lane = _mm_castsi128_ps(_mm_set_epi32(-1, 0, 0, 0));
            let float = _mm_add_ps(_mm_andnot_ps(count_lane, a), _mm_andnot_ps(count_lane, b));
            let int = _mm_castsi128_ps(_mm_add_epi32(_mm_castps_si128(a), _mm_castps_si128(b)));
            let mut out = Sums::default();
            _mm_store_ps(&mut out as *mut Sums as *mut f32, _mm_or_ps(float, _mm_and_ps(count_lane, int)));
            out
        }
        #[cfg(not(target_arch = "x86_64"))]
        Sums { xyz: [self.xyz[0] + o.xyz[0], self.xyz[1] + o.xyz[1], self.xyz[2] + o.xyz[2]], count: self.count + o.count }
    }

    /// The sums over the count (PCL's float division); on x86-64 one `divps`
    /// for the three (the division is most of the final pass's time).
    #[inline(always)]
    fn centroid(&self) -> [f32; 3] {
        let c = self.count as f32;
        #[cfg(target_arch = "x86_64")]
        // SAFETY: SSE is part of x86-64; `Sums` is 16 bytes, 16-aligned.
        unsafe {
            use std::arch::x86_64::*;
            let mut q = [0f32; 4];
            // The count lane zeroed first (a denormal as a float; see `plus`).
            let xyz = _mm_and_ps(_mm_load_ps(self as *const Sums as *const f32), _mm_castsi128_ps(_mm_set_epi32(0, -1, -1, -1)));
            _mm_storeu_ps(q.as_mut_ptr(), _mm_div_ps(xyz, _mm_set1_ps(c)));
            [q[0], q[1], q[2]]
        }
        #[cfg(not(target_arch = "x86_64"))]
        [self.xyz[0] / c, self.xyz[1] / c, self.xyz[2] / c]
    }

    /// `self` if `keep`, else zero (+0.0 sums, count 0), without a branch.
    #[inline(always)]
    fn kept_if(&self, keep: bool) -> Sums {
        let m = (keep as u32).wrapping_neg();
        let k = |v: f32| f32::from_bits(v.to_bits() & m);
        Sums { xyz: [k(self.xyz[0]), k(self.xyz[1]), k(self.xyz[2])], count: self.count & m }
    }
}

/// What the accumulation writes: partial sums of the voxels, each the sum of
/// one or more runs of consecutive kept points in one voxel (its *part*).
///
/// Why runs and a sort rather than a hash table of voxels: a table would be
/// looked up once per run at a random place (a cache miss per new voxel, the
/// table being larger than L2) and still need sorting into PCL's order. Here
/// a run is added to a small direct-mapped cache of recent voxels (in L1); a
/// voxel it evicts is written out as one part. Rows of an organized cloud
/// revisit the voxels of the rows just before, so this halves the parts on
/// real frames. A stable sort of the parts by PCL's linear index then brings
/// each voxel's parts together and puts the voxels in PCL's order.
///
/// A voxel's parts leave the cache in the order they were formed (a new part
/// of a voxel starts only once its previous one has left), so its float sums
/// are added in an order fixed by the input alone.
#[derive(Debug, Default)]
struct Parts {
    /// Packed absolute cell of each part (21 bits per axis, offset by [`HALF_RANGE`]) …
    key: Vec<u64>,
    /// … and its sums (count ≥ 1).
    sums: Vec<Sums>,
    /// The lowest and highest packed cell coordinate per axis over the parts
    /// (the accumulation tracks them; `u32::MAX` and 0 while there are none).
    lo: [u32; 3],
    hi: [u32; 3],
    /// The direct-mapped cache of open parts: (key or [`EMPTY`], sums).
    recent: Vec<(u64, Sums)>,
    /// The branch-free loop's buffers.
    #[cfg(target_arch = "x86_64")]
    chunk: runs_avx2::ChunkScratch,
}

impl Parts {
    /// Slots of the cache of open parts: 2⁹ × 32 B stay in L1 (a larger cache
    /// merges a little more but misses L1).
    const RECENT_BITS: u32 = 9;

    fn clear(&mut self) {
        self.key.clear();
        self.sums.clear();
        self.lo = [u32::MAX; 3];
        self.hi = [0; 3];
        self.recent.clear();
        self.recent.resize(1 << Self::RECENT_BITS, (EMPTY, Sums::default()));
    }

    /// Adds finished runs (voxel key, sums), in input order (see the type's
    /// docs). Branch-free: whether a run's voxel is in the cache is a coin
    /// toss on real clouds.
    #[inline(always)]
    fn add_runs(&mut self, runs: impl ExactSizeIterator<Item = (u64, Sums)>) {
        self.key.reserve(runs.len());
        self.sums.reserve(runs.len());
        let (keys, sums, mut n) = (self.key.as_mut_ptr(), self.sums.as_mut_ptr(), self.key.len());
        let recent: &mut [(u64, Sums); 1 << Self::RECENT_BITS] = (&mut self.recent[..]).try_into().expect("clear() sizes the cache");
        for (key, run) in runs {
            let slot = &mut recent[(key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - Self::RECENT_BITS)) as usize];
            let hit = slot.0 == key;
            // The slot's part is written out unconditionally and kept only
            // when evicted (a miss on an occupied slot).
            // SAFETY: n < the length before this call + the runs so far ≤ the capacity reserved above.
            unsafe {
                keys.add(n).write(slot.0);
                sums.add(n).write(slot.1);
            }
            n += (!hit & (slot.0 != EMPTY)) as usize;
            slot.1 = slot.1.kept_if(hit).plus(&run);
            slot.0 = key;
        }
        // SAFETY: every element below n was written above or before.
        unsafe {
            self.key.set_len(n);
            self.sums.set_len(n);
        }
    }

    /// Writes out the parts still open, after the last run.
    fn finish(&mut self) {
        for &(key, sums) in &self.recent {
            if key != EMPTY {
                self.key.push(key);
                self.sums.push(sums);
            }
        }
        self.recent.fill((EMPTY, Sums::default()));
    }

    /// Appends `other`'s parts (of a later part of the cloud) after these.
    fn append(&mut self, other: &Parts) {
        self.key.extend_from_slice(&other.key);
        self.sums.extend_from_slice(&other.sums);
        for k in 0..3 {
            self.lo[k] = self.lo[k].min(other.lo[k]);
            self.hi[k] = self.hi[k].max(other.hi[k]);
        }
    }
}

/// The points the accumulation keeps: finite, with `p[axis]` in `[lo, hi]`
/// (the pass-through test; the voxel grid alone keeps every finite point).
#[derive(Debug, Clone, Copy)]
struct Window {
    axis: usize,
    lo: f32,
    hi: f32,
}

impl Window {
    const FINITE: Window = Window { axis: 0, lo: f32::NEG_INFINITY, hi: f32::INFINITY };
}

const EMPTY: u64 = u64::MAX;

/// `floor(v)` as an integer, for |v| < 2^31 (SSE2 has no float floor; this avoids a libm call).
#[inline(always)]
fn ffloor(v: f32) -> i32 {
    let t = v as i32;
    t - ((v < t as f32) as i32)
}

/// Cells per axis on each side of the origin that the packed 21-bit cell
/// coordinates of the fast path cover (10 km at 1 cm); beyond, [`generic`] runs.
const HALF_RANGE: i32 = 1 << 20;

/// Down-samples `points` (finite; `bounds` their bounding box, as returned by
/// [`super::pass_through::pass_through`], or `None`) into `out` (cleared first).
///
/// Same result as PCL 1.13 `VoxelGrid<PointXYZ>` with `downsample_all_data`:
/// float sums per voxel divided by the count, in increasing linear voxel
/// index `i + j·nx + k·nx·ny` with `(i, j, k) = floor(p / leaf) - min_b` over
/// the bounding box. Keys are 64-bit, so only a grid of more than 2⁶⁴ voxels
/// (or coordinates beyond ±2⁶² leaves) is rejected.
pub fn voxel_grid(
    points: &[[f32; 3]],
    bounds: Option<Bounds>,
    params: &VoxelGridParams,
    scratch: &mut VoxelScratch,
    out: &mut Vec<[f32; 3]>,
) -> Result<(), PipelineError> {
    params.validate()?;
    out.clear();
    if accumulate_parallel(points, Window::FINITE, 1.0 / params.leaf, scratch).is_some() {
        emit_in_pcl_order(params, scratch, out);
        return Ok(());
    }
    match bounds.or_else(|| Bounds::of(points)) {
        Some(b) => generic(points, b, params, scratch, out),
        None => Ok(()),
    }
}

/// Pass-through and voxel grid in one read of the input, without building the
/// pass-through cloud: `out` is [`voxel_grid`] of
/// [`super::pass_through::pass_through`]`(points)`. Returns how many points passed.
#[rustfmt::skip]
pub fn pass_through_voxel_grid(points: &[[f32; 3]], pass: &PassThroughParams, params: &VoxelGridParams, scratch: &mut VoxelScratch, out: &mut Vec<[f32; 3]>) -> Result<usize, PipelineError> {
    params.validate()?;
    pass.validate()?;
    pass_through_voxel_grid_validated(points, pass, params, scratch, out)
}

/// [`pass_through_voxel_grid`] with both parameter sets already validated
/// (the pipeline checks them once).
pub(crate) fn pass_through_voxel_grid_validated(
    points: &[[f32; 3]],
    pass: &PassThroughParams,
    params: &VoxelGridParams,
    scratch: &mut VoxelScratch,
    out: &mut Vec<[f32; 3]>,
) -> Result<usize, PipelineError> {
    out.clear();
    let window = Window { axis: pass.axis.index(), lo: pass.min, hi: pass.max };
    if let Some(n) = accumulate_parallel(points, window, 1.0 / params.leaf, scratch) {
        emit_in_pcl_order(params, scratch, out);
        return Ok(n);
    }
    // Points too far from the origin for packed cells: the two stages apart.
    let mut passed = std::mem::take(&mut scratch.passed);
    let bounds = pass_through(points, pass, &mut passed);
    let r = match bounds {
        Some(b) => generic(&passed, b, params, scratch, out),
        None => Ok(()),
    };
    let n = passed.len();
    scratch.passed = passed;
    r.map(|()| n)
}

/// [`accumulate_runs`] into `s.parts` (inverse leaf `inv`); on a rayon pool of
/// more than one thread, the two halves of a large cloud in parallel, the
/// second half's parts appended to the first's.
fn accumulate_parallel(points: &[[f32; 3]], window: Window, inv: f32, s: &mut VoxelScratch) -> Option<usize> {
    if rayon::current_num_threads() < 2 || points.len() < 1 << 16 {
        return accumulate_runs(points, window, inv, &mut s.parts);
    }
    let (a, b) = points.split_at(points.len() / 2);
    let (r1, r2) = (&mut s.parts, &mut s.parts2);
    let (n1, n2) = rayon::join(|| accumulate_runs(a, window, inv, r1), || accumulate_runs(b, window, inv, r2));
    let n = n1? + n2?;
    s.parts.append(&s.parts2);
    Some(n)
}

/// The parts (see [`Parts`]) of the points `window` keeps (cells
/// `floor(p · inv)`), into `parts` (cleared first): on CPUs with AVX2 by the
/// branch-free loop of [`runs_avx2`], otherwise (the rover's board may have no
/// AVX2: no build-wide target-cpu) by [`accumulate_runs_body`]. Same parts
/// either way, bit for bit (the same runs, added in the same order).
/// Returns how many points were kept, or `None` when a kept point's cell is
/// beyond ±[`HALF_RANGE`] or more than 2³² points were kept.
fn accumulate_runs(points: &[[f32; 3]], window: Window, inv: f32, parts: &mut Parts) -> Option<usize> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("popcnt") && points.len() <= u32::MAX as usize {
        // SAFETY: the CPU supports AVX2 (and so SSE4.1) and POPCNT, checked just above.
        return unsafe { runs_avx2::accumulate_runs(points, window, inv, parts) };
    }
    accumulate_runs_portable(points, window, inv, parts)
}

/// [`accumulate_runs_body`] with the window's axis a constant inside the loop.
fn accumulate_runs_portable(points: &[[f32; 3]], w: Window, inv: f32, parts: &mut Parts) -> Option<usize> {
    parts.clear();
    let n = match w.axis {
        0 => accumulate_runs_body(points, |p| keep(p, 0, w.lo, w.hi), inv, parts),
        1 => accumulate_runs_body(points, |p| keep(p, 1, w.lo, w.hi), inv, parts),
        _ => accumulate_runs_body(points, |p| keep(p, 2, w.lo, w.hi), inv, parts),
    };
    parts.finish();
    n
}

/// Adds the runs of the points accepted by `take` to `parts` (and widens its
/// bounds to them), keyed by absolute cell (see [`accumulate_runs`]).
#[inline(always)]
fn accumulate_runs_body(points: &[[f32; 3]], take: impl Fn(&[f32; 3]) -> bool, inv: f32, parts: &mut Parts) -> Option<usize> {
    const M: u64 = (1 << 21) - 1;
    let mut n = 0usize;
    let mut out_of_range = false;
    // The current voxel as scaled-space cell [c, c+1) per axis: a point inside
    // it needs no floor (`c ≤ s < c+1` ⇔ `floor(s) = c` while |c| < 2^24).
    let mut cur_lo = [f32::NAN; 3];
    let mut cur_hi = [f32::NAN; 3];
    // The open run, summed in registers (a different float summation order
    // than PCL's sort, which is unspecified too: both agree to ~1e-7).
    let mut cur = (EMPTY, [0f32; 3], 0u32);
    for p in points {
        if !take(p) {
            continue;
        }
        n += 1;
        let sc = [p[0] * inv, p[1] * inv, p[2] * inv];
        let inside = (sc[0] >= cur_lo[0]) & (sc[0] < cur_hi[0])
            & (sc[1] >= cur_lo[1]) & (sc[1] < cur_hi[1])
            & (sc[2] >= cur_lo[2]) & (sc[2] < cur_hi[2]);
        if !inside {
            if cur.2 > 0 {
                parts.add_runs(std::iter::once((cur.0, Sums { xyz: cur.1, count: cur.2 })));
            }
            let c = [ffloor(sc[0]), ffloor(sc[1]), ffloor(sc[2])];
            out_of_range |= c.iter().any(|&v| !(-HALF_RANGE..HALF_RANGE).contains(&v));
            // Out-of-range cells alias here; the flag discards the result.
            let key = ((c[0] + HALF_RANGE) as u64 & M)
                | (((c[1] + HALF_RANGE) as u64 & M) << 21)
                | (((c[2] + HALF_RANGE) as u64 & M) << 42);
            for k in 0..3 {
                let v = (c[k] + HALF_RANGE) as u32;
                parts.lo[k] = parts.lo[k].min(v);
                parts.hi[k] = parts.hi[k].max(v);
            }
            cur = (key, [0.0; 3], 0);
            cur_lo = [c[0] as f32, c[1] as f32, c[2] as f32];
            cur_hi = [cur_lo[0] + 1.0, cur_lo[1] + 1.0, cur_lo[2] + 1.0];
        }
        cur.1[0] += p[0];
        cur.1[1] += p[1];
        cur.1[2] += p[2];
        cur.2 += 1;
    }
    if cur.2 > 0 {
        parts.add_runs(std::iter::once((cur.0, Sums { xyz: cur.1, count: cur.2 })));
    }
    (!out_of_range && n <= u32::MAX as usize).then_some(n)
}

/// Writes the centroids of the accumulated voxels in PCL's order: by linear
/// index over the occupied cells' bounding box (floor is monotonic, so PCL's
/// `min_b = floor(min_p / leaf)` is the lowest occupied cell), each the sum of
/// its parts in the order they were written over the sum of their counts.
fn emit_in_pcl_order(params: &VoxelGridParams, s: &mut VoxelScratch, out: &mut Vec<[f32; 3]>) {
    const M: u64 = (1 << 21) - 1;
    let parts = &s.parts;
    if parts.key.is_empty() {
        return;
    }
    let (lo, hi) = (parts.lo.map(u64::from), parts.hi.map(u64::from));
    // ≤ 2^21 per axis, so ≤ 2^63 cells: no overflow.
    let (m1, m2) = (hi[0] - lo[0] + 1, (hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1));
    let cells = m2 * (hi[2] - lo[2] + 1);
    let linear = |c: u64| ((c & M) - lo[0]) + (((c >> 21) & M) - lo[1]) * m1 + ((c >> 42) - lo[2]) * m2;
    let key_bits = 64 - (cells.max(2) - 1).leading_zeros();
    let part_bits = 64 - (parts.key.len().max(2) as u64 - 1).leading_zeros();
    let min_pts = params.min_points_per_voxel.max(1);
    if key_bits + part_bits <= 64 {
        s.keys.clear();
        s.keys.extend(parts.key.iter().enumerate().map(|(i, &c)| (linear(c) << part_bits) | i as u64));
        radix_sort_bits(&mut s.keys, &mut s.tmp, part_bits, key_bits);
        let mask = (1u64 << part_bits) - 1;
        sum_sorted_parts(parts, &s.keys, |&k| (k >> part_bits, (k & mask) as usize), min_pts, out);
    } else {
        s.wide.clear();
        s.wide.extend(parts.key.iter().enumerate().map(|(i, &c)| (linear(c), i as u32)));
        s.wide.sort_unstable();
        sum_sorted_parts(parts, &s.wide, |&(lin, i)| (lin, i as usize), min_pts, out);
    }
}

/// Pushes one centroid per voxel with at least `min_pts` points, given the
/// parts `sorted` in increasing linear index (`at` gives an entry's linear
/// index and part): each voxel's parts added up in the order they were
/// written, from zero (as PCL's float sums start from zero).
#[inline(always)]
fn sum_sorted_parts<T>(parts: &Parts, sorted: &[T], at: impl Fn(&T) -> (u64, usize), min_pts: u32, out: &mut Vec<[f32; 3]>) {
    let (mut voxel, mut sum) = (EMPTY, Sums::default());
    for e in sorted {
        let (lin, i) = at(e);
        if lin != voxel {
            if sum.count >= min_pts {
                out.push(sum.centroid());
            }
            (voxel, sum) = (lin, Sums::default());
        }
        sum.add(&parts.sums[i]);
    }
    if sum.count >= min_pts {
        out.push(sum.centroid());
    }
}

/// Any grid that fits 64-bit keys: i64 cells from `floor` in float, a sort of (key, index) pairs.
fn generic(
    points: &[[f32; 3]],
    b: Bounds,
    params: &VoxelGridParams,
    scratch: &mut VoxelScratch,
    out: &mut Vec<[f32; 3]>,
) -> Result<(), PipelineError> {
    out.clear();
    if points.len() > u32::MAX as usize {
        return Err(PipelineError::TooManyPoints(points.len()));
    }
    // PCL: inverse_leaf_size_ = 1 / leaf in float; cells floor(p * inv) in float.
    let inv = 1.0f32 / params.leaf;
    let cell = |v: f32| -> Result<i64, PipelineError> {
        let c = (v * inv).floor();
        if !(c.abs() <= (1u64 << 62) as f32) {
            return Err(PipelineError::VoxelOverflow(format!("coordinate {v} is {c} leaves from the origin")));
        }
        Ok(c as i64)
    };
    let min_b = [cell(b.min[0])?, cell(b.min[1])?, cell(b.min[2])?];
    let max_b = [cell(b.max[0])?, cell(b.max[1])?, cell(b.max[2])?];
    let div = [(max_b[0] - min_b[0] + 1) as u64, (max_b[1] - min_b[1] + 1) as u64, (max_b[2] - min_b[2] + 1) as u64];
    div[0]
        .checked_mul(div[1])
        .and_then(|v| v.checked_mul(div[2]))
        .ok_or_else(|| PipelineError::VoxelOverflow(format!("{}×{}×{} voxels exceed 2^64", div[0], div[1], div[2])))?;
    let mul = [1u64, div[0], div[0] * div[1]];
    let key_of = |p: &[f32; 3]| -> u64 {
        let i = ((p[0] * inv).floor() as i64 - min_b[0]) as u64;
        let j = ((p[1] * inv).floor() as i64 - min_b[1]) as u64;
        let k = ((p[2] * inv).floor() as i64 - min_b[2]) as u64;
        i * mul[0] + j * mul[1] + k * mul[2]
    };
    let wide = &mut scratch.wide;
    wide.clear();
    wide.extend(points.iter().enumerate().map(|(i, p)| (key_of(p), i as u32)));
    wide.sort_unstable();
    accumulate_sorted(wide.len(), |n| (wide[n].0, wide[n].1 as usize), points, params.min_points_per_voxel.max(1) as usize, out);
    Ok(())
}

/// Walks `(key, point index)` pairs in key order and pushes one centroid per
/// run of equal keys with at least `min_pts` points (float sums, as PCL).
#[inline]
fn accumulate_sorted(
    len: usize,
    at: impl Fn(usize) -> (u64, usize),
    points: &[[f32; 3]],
    min_pts: usize,
    out: &mut Vec<[f32; 3]>,
) {
    let mut n = 0;
    while n < len {
        let (key, first) = at(n);
        let mut s = points[first];
        let mut m = n + 1;
        while m < len {
            let (k, i) = at(m);
            if k != key {
                break;
            }
            let p = points[i];
            s[0] += p[0];
            s[1] += p[1];
            s[2] += p[2];
            m += 1;
        }
        let count = m - n;
        if count >= min_pts {
            let c = count as f32;
            out.push([s[0] / c, s[1] / c, s[2] / c]);
        }
        n = m;
    }
}

/// Stable LSD radix sort of `v` by bits `lo .. lo + bits` (higher bits must be zero).
pub(crate) fn radix_sort_bits(v: &mut Vec<u64>, tmp: &mut Vec<u64>, lo: u32, bits: u32) {
    if bits == 0 || v.len() < 2 {
        return;
    }
    const MAX_DIGIT: u32 = 11;
    let passes = bits.div_ceil(MAX_DIGIT);
    let digit = bits.div_ceil(passes);
    tmp.clear();
    tmp.resize(v.len(), 0);
    let mut hist = vec![[0u32; 4]; 1 << digit];
    for p in 0..passes {
        if radix_pass(v, tmp, lo + p * digit, (1 << digit) - 1, &mut hist) {
            std::mem::swap(v, tmp);
        }
    }
}

/// One stable counting-sort pass of `v` into `out` by the digit `(x >> shift) & mask`
/// (`hist` has `mask + 1` entries). Returns false, with `out` untouched, when
/// every element has the same digit (the pass would be the identity).
///
/// Why four quarters: neighbouring keys often share a digit, and one running
/// offset per digit would chain each element's store on the one before (a
/// store-to-load forward per element). `v`'s four contiguous quarters each get
/// their own offsets, taken in turn: four independent chains, and still stable
/// because each quarter's bucket range lies after the previous quarter's.
#[inline(never)]
fn radix_pass(v: &[u64], out: &mut [u64], shift: u32, mask: u64, hist: &mut [[u32; 4]]) -> bool {
    let digit = |x: u64| ((x >> shift) & mask) as usize;
    let quarter = v.len().div_ceil(4);
    let q: [&[u64]; 4] = std::array::from_fn(|k| &v[(k * quarter).min(v.len())..((k + 1) * quarter).min(v.len())]);
    // The last quarter is the shortest; the others' extra elements go after the interleaved loop.
    let common = q[3].len();
    hist.fill([0; 4]);
    for i in 0..common {
        for k in 0..4 {
            hist[digit(q[k][i])][k] += 1;
        }
    }
    for k in 0..3 {
        for &x in &q[k][common..] {
            hist[digit(x)][k] += 1;
        }
    }
    let mut sum = 0u32;
    for h in hist.iter_mut() {
        let total = h[0] + h[1] + h[2] + h[3];
        if total as usize == v.len() {
            return false;
        }
        for c in h.iter_mut() {
            let t = *c;
            *c = sum;
            sum += t;
        }
    }
    for i in 0..common {
        for k in 0..4 {
            let x = q[k][i];
            let slot = &mut hist[digit(x)][k];
            out[*slot as usize] = x;
            *slot += 1;
        }
    }
    for k in 0..3 {
        for &x in &q[k][common..] {
            let slot = &mut hist[digit(x)][k];
            out[*slot as usize] = x;
            *slot += 1;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::pass_through::Axis;

    #[test]
    fn radix_matches_std_sort() {
        let mut x: u64 = 0x9e3779b97f4a7c15;
        let mut v: Vec<u64> = (0..5000u64)
            .map(|i| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                ((x % 1_000_003) << 13) | i
            })
            .collect();
        let mut want = v.clone();
        want.sort();
        radix_sort_bits(&mut v, &mut Vec::new(), 13, 20);
        assert_eq!(v, want);
    }

    #[test]
    fn centroids_in_linear_index_order() {
        // Leaf 1: voxels (0,0,0) twice, (1,0,0), (0,1,0), (0,0,1).
        let pts = [[0.0, 0.0, 1.5], [0.2, 0.4, 0.0], [0.6, 0.0, 0.0], [1.5, 0.5, 0.5], [0.5, 1.5, 0.5]];
        let mut out = Vec::new();
        voxel_grid(&pts, None, &VoxelGridParams { leaf: 1.0, min_points_per_voxel: 0 }, &mut VoxelScratch::default(), &mut out).unwrap();
        assert_eq!(out, vec![[0.4, 0.2, 0.0], [1.5, 0.5, 0.5], [0.5, 1.5, 0.5], [0.0, 0.0, 1.5]]);
        voxel_grid(&pts, None, &VoxelGridParams { leaf: 1.0, min_points_per_voxel: 2 }, &mut VoxelScratch::default(), &mut out).unwrap();
        assert_eq!(out, vec![[0.4, 0.2, 0.0]]);
    }

    #[test]
    fn far_coordinates_take_the_exact_path() {
        // 200 km from the origin at 1 cm: 2e7 cells, beyond the fast path's 2^20.
        let pts = [[2e5, 0.0, 0.0], [2e5, 0.0, 0.5], [2e5 + 1.0, 0.0, 0.0]];
        let mut out = Vec::new();
        voxel_grid(&pts, None, &VoxelGridParams { leaf: 0.01, min_points_per_voxel: 0 }, &mut VoxelScratch::default(), &mut out).unwrap();
        assert_eq!(out, vec![pts[0], pts[2], pts[1]]);
    }

    /// Same voxels in the same order, centroids within `tol` (the paths add a
    /// voxel's points in different groupings, so the last bits may differ).
    fn assert_close(a: &[[f32; 3]], b: &[[f32; 3]], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(b) {
            assert!((0..3).all(|k| (p[k] - q[k]).abs() < tol), "{p:?} vs {q:?}");
        }
    }

    #[test]
    fn fast_path_matches_exact_path() {
        let mut x: u32 = 12345;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x % 10_000) as f32 / 2500.0 - 1.0
        };
        let pts: Vec<[f32; 3]> = (0..20_000).map(|_| [rnd(), rnd(), rnd()]).collect();
        let vp = VoxelGridParams { leaf: 0.1, min_points_per_voxel: 2 };
        let (mut fast, mut exact) = (Vec::new(), Vec::new());
        voxel_grid(&pts, None, &vp, &mut VoxelScratch::default(), &mut fast).unwrap();
        generic(&pts, Bounds::of(&pts).unwrap(), &vp, &mut VoxelScratch::default(), &mut exact).unwrap();
        assert!(fast.len() > 200, "{}", fast.len());
        assert_close(&fast, &exact, 1e-6);
    }

    #[test]
    fn fused_equals_pass_through_then_voxel_grid() {
        let mut x: u32 = 777;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x % 10_000) as f32 / 2500.0 - 2.0
        };
        let pts: Vec<[f32; 3]> = (0..20_000).map(|i| if i % 7 == 0 { [f32::NAN; 3] } else { [rnd(), rnd(), rnd()] }).collect();
        let pass = PassThroughParams { axis: Axis::Z, min: -0.5, max: 1.5 };
        let vp = VoxelGridParams { leaf: 0.1, min_points_per_voxel: 2 };
        let (mut a, mut va, mut vb) = (Vec::new(), Vec::new(), Vec::new());
        let bounds = pass_through(&pts, &pass, &mut a);
        voxel_grid(&a, bounds, &vp, &mut VoxelScratch::default(), &mut va).unwrap();
        let n = pass_through_voxel_grid(&pts, &pass, &vp, &mut VoxelScratch::default(), &mut vb).unwrap();
        assert_eq!(n, a.len());
        assert!(va.len() > 200, "{}", va.len());
        assert_eq!(va, vb);
        // Far away (the unfused fallback) gives the same as well.
        let far: Vec<[f32; 3]> = pts.iter().map(|p| [p[0] + 2e5, p[1], p[2]]).collect();
        let (mut fa, mut fva, mut fvb) = (Vec::new(), Vec::new(), Vec::new());
        let fb = pass_through(&far, &pass, &mut fa);
        voxel_grid(&fa, fb, &vp, &mut VoxelScratch::default(), &mut fva).unwrap();
        assert_eq!(pass_through_voxel_grid(&far, &pass, &vp, &mut VoxelScratch::default(), &mut fvb).unwrap(), fa.len());
        assert_eq!(fva, fvb);
    }

    /// The portable loop (what a rover board without AVX2 runs) and the
    /// dispatched one (the branch-free AVX2 loop here) write the same runs,
    /// bit for bit: with and without a pass-through window on each axis,
    /// holes, lengths that are not a multiple of the block or the chunk, a run
    /// across chunks, and an out-of-range point.
    #[test]
    fn portable_and_dispatched_loops_agree() {
        let pts: Vec<[f32; 3]> = (0..50_003).map(|i| {
            let (u, v) = ((i % 250) as f32, (i / 250) as f32);
            if i % 11 == 0 || (i / 7) % 13 == 0 { [f32::NAN; 3] } else { [u * 0.004 - 0.5, v * 0.004 - 0.4, 1.0 + 0.2 * (u * 0.03).cos()] }
        }).collect();
        let inv = 1.0 / 0.01f32;
        let same = |a: &Parts, b: &Parts| {
            a.key == b.key && (a.lo, a.hi) == (b.lo, b.hi)
                && a.sums.iter().zip(&b.sums).all(|(x, y)| x.count == y.count && (0..3).all(|k| x.xyz[k].to_bits() == y.xyz[k].to_bits()))
        };
        let windows = [Window::FINITE, Window { axis: 0, lo: -0.3, hi: 0.4 }, Window { axis: 1, lo: -0.37, hi: 1e9 }, Window { axis: 2, lo: 1.05, hi: 1.15 }];
        for (w, len) in windows.iter().zip([50_003, 49_999, 1024 * 7 + 5, 3]) {
            let (mut a, mut b) = (Parts::default(), Parts::default());
            let ra = accumulate_runs(&pts[..len], *w, inv, &mut a);
            let rb = accumulate_runs_portable(&pts[..len], *w, inv, &mut b);
            assert_eq!(ra, rb, "{w:?}");
            assert!(same(&a, &b), "{w:?}: {} vs {} parts", a.key.len(), b.key.len());
            assert!(len < 100 || a.key.len() > 500, "{w:?}: {}", a.key.len());
            assert!(a.sums.iter().all(|v| v.count > 0) && a.key.windows(2).all(|k| k[0] != k[1]), "{w:?}");
        }
        // A thousand points in one voxel spanning chunk boundaries: one run.
        let one: Vec<[f32; 3]> = (0..3000).map(|i| [0.001 * (i % 7) as f32, 0.002, 0.003 * (i % 3) as f32]).collect();
        let (mut a, mut b) = (Parts::default(), Parts::default());
        assert_eq!(accumulate_runs(&one, Window::FINITE, inv, &mut a), accumulate_runs_portable(&one, Window::FINITE, inv, &mut b));
        assert_eq!((a.key.len(), a.sums[0].count), (1, 3000));
        assert!(same(&a, &b));
        // A kept point beyond the packed cells' range sends both to the exact path.
        let mut far = pts[..2000].to_vec();
        far[1500] = [0.0, 2e5, 1.0];
        let (mut a, mut b) = (Parts::default(), Parts::default());
        assert_eq!(accumulate_runs(&far, Window::FINITE, inv, &mut a), None);
        assert_eq!(accumulate_runs_portable(&far, Window::FINITE, inv, &mut b), None);
        // ... but not when the window drops it.
        let w = Window { axis: 1, lo: -1.0, hi: 1.0 };
        let (mut a, mut b) = (Parts::default(), Parts::default());
        assert!(accumulate_runs(&far, w, inv, &mut a).is_some());
        assert_eq!(accumulate_runs(&far, w, inv, &mut a), accumulate_runs_portable(&far, w, inv, &mut b));
        assert!(same(&a, &b));
    }

    /// A voxel visited by several runs (rows of an organized cloud) gets the
    /// sum of all of them, and the fast path still equals the exact one on
    /// such a cloud (runs of many points, not just single points).
    #[test]
    fn runs_of_one_voxel_are_summed_together() {
        // 200 × 100 grid at 2 mm, leaf 1 cm: runs of 5 points, 5 rows per voxel.
        let pts: Vec<[f32; 3]> = (0..20_000).map(|i| [(i % 200) as f32 * 0.002 + 0.0005, (i / 200) as f32 * 0.002 + 0.0005, 1.0]).collect();
        let vp = VoxelGridParams { leaf: 0.01, min_points_per_voxel: 0 };
        let mut s = VoxelScratch::default();
        let mut fast = Vec::new();
        voxel_grid(&pts, None, &vp, &mut s, &mut fast).unwrap();
        assert!(s.parts.key.len() >= 800, "{}", s.parts.key.len());
        assert_eq!(fast.len(), 40 * 20);
        let mut exact = Vec::new();
        generic(&pts, Bounds::of(&pts).unwrap(), &vp, &mut VoxelScratch::default(), &mut exact).unwrap();
        assert_close(&fast, &exact, 1e-6);
        // 25 points per voxel: min_points 26 drops all, 25 keeps all.
        for (m, want) in [(25, 800), (26, 0)] {
            voxel_grid(&pts, None, &VoxelGridParams { leaf: 0.01, min_points_per_voxel: m }, &mut s, &mut fast).unwrap();
            assert_eq!(fast.len(), want, "min_points {m}");
        }
    }

    #[test]
    fn two_threads_give_the_same_voxels() {
        let pts: Vec<[f32; 3]> = (0..200_000).map(|i| {
            let (u, v) = ((i % 500) as f32, (i / 500) as f32);
            [u * 0.004 - 1.0, v * 0.004 - 0.8, 1.0 + 0.3 * (u * 0.01).sin()]
        }).collect();
        let vp = VoxelGridParams { leaf: 0.02, min_points_per_voxel: 0 };
        let mut one = Vec::new();
        rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| {
            voxel_grid(&pts, None, &vp, &mut VoxelScratch::default(), &mut one).unwrap()
        });
        let mut two = Vec::new();
        rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(|| {
            voxel_grid(&pts, None, &vp, &mut VoxelScratch::default(), &mut two).unwrap()
        });
        assert!(one.len() > 1000);
        assert_close(&one, &two, 1e-5);
    }

    #[test]
    fn huge_grids_use_wide_keys_and_absurd_ones_are_rejected() {
        // 1 mm leaf over 10 km in each axis: 10^21 voxels do not fit 64 bits.
        let pts = [[0.0, 0.0, 0.0], [1e4, 1e4, 1e4]];
        let e = voxel_grid(&pts, None, &VoxelGridParams { leaf: 1e-3, min_points_per_voxel: 0 }, &mut VoxelScratch::default(), &mut Vec::new()).unwrap_err();
        assert!(matches!(e, PipelineError::VoxelOverflow(_)), "{e}");
        // 1 mm over 1 km in two axes: 10^12 voxels, more than PCL's int32 allows, fine here.
        let pts = [[0.0, 0.0, 0.0], [1000.0, 1000.0, 0.0], [1000.0, 1000.0, 0.0002]];
        let mut out = Vec::new();
        voxel_grid(&pts, None, &VoxelGridParams { leaf: 1e-3, min_points_per_voxel: 0 }, &mut VoxelScratch::default(), &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert!((out[1][2] - 0.0001).abs() < 1e-6);
        let e = VoxelGridParams { leaf: 0.0, min_points_per_voxel: 0 }.validate().unwrap_err();
        assert!(e.to_string().contains("leaf"), "{e}");
    }
}
