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
    table: VoxelTable,
    /// The second half's table when two threads accumulate.
    table2: VoxelTable,
}

/// Open-addressing map from a voxel's packed absolute cell to a dense id, with per-voxel sums.
#[derive(Debug, Default)]
struct VoxelTable {
    /// (packed cell, id, epoch) per slot; a slot of an older epoch is free,
    /// so clearing the table is one increment, not a write per voxel.
    slots: Vec<(u64, u32, u32)>,
    epoch: u32,
    cell: Vec<u64>,
    /// x, y, z sums and the point count.
    acc: Vec<([f32; 3], u32)>,
    /// The branch-free loop's buffers.
    #[cfg(target_arch = "x86_64")]
    runs: runs_avx2::RunScratch,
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

impl VoxelTable {
    fn clear(&mut self) {
        self.epoch = self.epoch.wrapping_add(1);
        if self.slots.len() < 1 << 12 || self.epoch == 0 {
            let len = self.slots.len().max(1 << 12);
            self.slots.clear();
            self.slots.resize(len, (EMPTY, 0, 0));
            self.epoch = 1;
        }
        self.cell.clear();
        self.acc.clear();
    }

    #[inline]
    fn slot_of(key: u64, mask: usize) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as usize & mask
    }

    /// Hints the CPU to fetch `key`'s first slot (the lookup that follows then
    /// finds it in cache; a voxel's first lookup otherwise misses it).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn prefetch(&self, key: u64) {
        let s = Self::slot_of(key, self.slots.len() - 1);
        // SAFETY: a prefetch has no effect on memory; `s` is within `slots`.
        unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(self.slots.as_ptr().add(s) as *const i8) };
    }

    /// The id of `key`'s voxel, created (with zero sums) if new.
    #[inline]
    fn id(&mut self, key: u64) -> usize {
        let mask = self.slots.len() - 1;
        let mut s = Self::slot_of(key, mask);
        loop {
            let (k, id, epoch) = self.slots[s];
            if epoch != self.epoch {
                break;
            }
            if k == key {
                return id as usize;
            }
            s = (s + 1) & mask;
        }
        let id = self.cell.len();
        self.slots[s] = (key, id as u32, self.epoch);
        self.cell.push(key);
        self.acc.push(([0.0; 3], 0));
        if self.cell.len() * 2 > self.slots.len() {
            self.grow();
        }
        id
    }

    fn grow(&mut self) {
        let cap = self.slots.len() * 2;
        self.slots.clear();
        self.slots.resize(cap, (EMPTY, 0, 0));
        self.epoch = 1;
        for (id, &key) in self.cell.iter().enumerate() {
            let mut s = Self::slot_of(key, cap - 1);
            while self.slots[s].2 == self.epoch {
                s = (s + 1) & (cap - 1);
            }
            self.slots[s] = (key, id as u32, self.epoch);
        }
    }
}

/// A direct-mapped cache of recently used voxels in front of a [`VoxelTable`].
/// Nearby points (the previous column and row of an organized cloud) mostly
/// share voxels: the cache stays in L1, where the table itself would miss the
/// cache on every lookup.
struct RecentVoxels(Vec<(u64, u32)>);

impl RecentVoxels {
    const BITS: u32 = 11;

    fn new() -> Self {
        RecentVoxels(vec![(EMPTY, 0); 1 << Self::BITS])
    }

    /// The id of `key`'s voxel in `t` (created if new).
    #[inline(always)]
    fn id(&mut self, t: &mut VoxelTable, key: u64) -> usize {
        let slot = &mut self.0[(key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - Self::BITS)) as usize];
        if slot.0 != key {
            *slot = (key, t.id(key) as u32);
        }
        slot.1 as usize
    }
}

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
    if let Some((_, b)) = accumulate_parallel(points, Window::FINITE, params, scratch) {
        if let Some(b) = b {
            emit_in_pcl_order(b, params, scratch, out);
        }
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
    if let Some((n, b)) = accumulate_parallel(points, window, params, scratch) {
        if let Some(b) = b {
            emit_in_pcl_order(b, params, scratch, out);
        }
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

/// [`accumulate_cells`] into `s.table`; on a rayon pool of more than one
/// thread, the two halves of a large cloud in parallel, merged.
fn accumulate_parallel(
    points: &[[f32; 3]],
    window: Window,
    params: &VoxelGridParams,
    s: &mut VoxelScratch,
) -> Option<(usize, Option<CellBounds>)> {
    if rayon::current_num_threads() < 2 || points.len() < 1 << 16 {
        return accumulate_cells(points, window, params, &mut s.table);
    }
    let (a, b) = points.split_at(points.len() / 2);
    let (t1, t2) = (&mut s.table, &mut s.table2);
    let (r1, r2) = rayon::join(|| accumulate_cells(a, window, params, t1), || accumulate_cells(b, window, params, t2));
    let ((n1, b1), (n2, b2)) = (r1?, r2?);
    for (&key, &(sum, count)) in s.table2.cell.iter().zip(&s.table2.acc) {
        let id = s.table.id(key);
        flush(&mut s.table.acc[id], sum, count);
    }
    let bounds = match (b1, b2) {
        (Some((l1, h1)), Some((l2, h2))) => {
            Some(([l1[0].min(l2[0]), l1[1].min(l2[1]), l1[2].min(l2[2])], [h1[0].max(h2[0]), h1[1].max(h2[1]), h1[2].max(h2[2])]))
        }
        (x, y) => x.or(y),
    };
    Some((n1 + n2, bounds))
}

/// The voxels of the points `window` keeps: on CPUs with AVX2 by the
/// branch-free loop of [`runs_avx2`], otherwise (the rover's board may have
/// no AVX2: no build-wide target-cpu) by [`accumulate_cells_body`]. Same
/// results either way, bit for bit.
fn accumulate_cells(
    points: &[[f32; 3]],
    window: Window,
    params: &VoxelGridParams,
    t: &mut VoxelTable,
) -> Option<(usize, Option<CellBounds>)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("popcnt") && points.len() <= u32::MAX as usize {
        // SAFETY: the CPU supports AVX2 (and so SSE4.1) and POPCNT, checked just above.
        return unsafe { runs_avx2::accumulate_cells(points, window, params, t) };
    }
    accumulate_cells_portable(points, window, params, t)
}

/// [`accumulate_cells_body`] with the window's axis a constant inside the loop.
fn accumulate_cells_portable(
    points: &[[f32; 3]],
    w: Window,
    params: &VoxelGridParams,
    t: &mut VoxelTable,
) -> Option<(usize, Option<CellBounds>)> {
    match w.axis {
        0 => accumulate_cells_body(points, |p| keep(p, 0, w.lo, w.hi), params, t),
        1 => accumulate_cells_body(points, |p| keep(p, 1, w.lo, w.hi), params, t),
        _ => accumulate_cells_body(points, |p| keep(p, 2, w.lo, w.hi), params, t),
    }
}

/// Sums the points accepted by `take` per voxel, keyed by absolute cell.
/// Returns the count taken and the lowest and highest occupied cell per axis
/// (`None` if none), or `None` when a cell is beyond ±[`HALF_RANGE`].
#[inline(always)]
fn accumulate_cells_body(
    points: &[[f32; 3]],
    take: impl Fn(&[f32; 3]) -> bool,
    params: &VoxelGridParams,
    t: &mut VoxelTable,
) -> Option<(usize, Option<CellBounds>)> {
    let inv = 1.0f32 / params.leaf;
    const M: u64 = (1 << 21) - 1;
    t.clear();
    let mut n = 0usize;
    let mut out_of_range = false;
    let mut recent = RecentVoxels::new();
    // The current voxel as scaled-space cell [c, c+1) per axis: a point inside
    // it needs no floor (`c ≤ s < c+1` ⇔ `floor(s) = c` while |c| < 2^24).
    let mut cur_lo = [f32::NAN; 3];
    let mut cur_hi = [f32::NAN; 3];
    // The run of points in the current voxel is summed in registers and added
    // to the voxel's sums when the run ends (a different float summation order
    // than PCL's sort, which is unspecified too: both agree to ~1e-7).
    let mut cur = (usize::MAX, [0f32; 3], 0u32);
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
                flush(&mut t.acc[cur.0], cur.1, cur.2);
            }
            let c = [ffloor(sc[0]), ffloor(sc[1]), ffloor(sc[2])];
            out_of_range |= c.iter().any(|&v| !(-HALF_RANGE..HALF_RANGE).contains(&v));
            // Out-of-range cells alias here; the flag discards the result.
            let key = ((c[0] + HALF_RANGE) as u64 & M)
                | (((c[1] + HALF_RANGE) as u64 & M) << 21)
                | (((c[2] + HALF_RANGE) as u64 & M) << 42);
            cur = (recent.id(t, key), [0.0; 3], 0);
            cur_lo = [c[0] as f32, c[1] as f32, c[2] as f32];
            cur_hi = [cur_lo[0] + 1.0, cur_lo[1] + 1.0, cur_lo[2] + 1.0];
        }
        cur.1[0] += p[0];
        cur.1[1] += p[1];
        cur.1[2] += p[2];
        cur.2 += 1;
    }
    if cur.2 > 0 {
        flush(&mut t.acc[cur.0], cur.1, cur.2);
    }
    finish_cells(t, n, out_of_range)
}

/// The accumulation's result from its table: `None` when a cell was out of
/// range or too many points were kept, else the count and the occupied cells' bounds.
fn finish_cells(t: &VoxelTable, n: usize, out_of_range: bool) -> Option<(usize, Option<CellBounds>)> {
    const M: u64 = (1 << 21) - 1;
    if out_of_range || n > u32::MAX as usize {
        return None;
    }
    if n == 0 {
        return Some((0, None));
    }
    let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
    for &c in &t.cell {
        for k in 0..3 {
            let v = ((c >> (21 * k)) & M) as i32 - HALF_RANGE;
            lo[k] = lo[k].min(v);
            hi[k] = hi[k].max(v);
        }
    }
    Some((n, Some((lo, hi))))
}

#[inline(always)]
fn flush(acc: &mut ([f32; 3], u32), sum: [f32; 3], count: u32) {
    acc.0[0] += sum[0];
    acc.0[1] += sum[1];
    acc.0[2] += sum[2];
    acc.1 += count;
}

/// Lowest and highest occupied cell per axis.
type CellBounds = ([i32; 3], [i32; 3]);

/// Writes the centroids of the accumulated voxels in PCL's order: by linear
/// index over the cell bounding box `(lo, hi)` (floor is monotonic, so PCL's
/// `min_b = floor(min_p / leaf)` is the lowest occupied cell).
fn emit_in_pcl_order((lo, hi): CellBounds, params: &VoxelGridParams, s: &mut VoxelScratch, out: &mut Vec<[f32; 3]>) {
    let div = [(hi[0] - lo[0] + 1) as u64, (hi[1] - lo[1] + 1) as u64, (hi[2] - lo[2] + 1) as u64];
    // ≤ 2^21 per axis, so ≤ 2^63 cells: no overflow.
    let cells = div[0] * div[1] * div[2];
    let (m1, m2) = (div[0], div[0] * div[1]);
    const M: u64 = (1 << 21) - 1;
    let off = |c: u64, k: usize| (c & M) as i64 - HALF_RANGE as i64 - lo[k] as i64;
    let t = &s.table;
    let linear = |c: u64| off(c, 0) as u64 + off(c >> 21, 1) as u64 * m1 + off(c >> 42, 2) as u64 * m2;
    let nvox = t.cell.len();
    let key_bits = 64 - (cells.max(2) - 1).leading_zeros();
    let id_bits = 64 - (nvox.max(2) as u64 - 1).leading_zeros();
    let min_pts = params.min_points_per_voxel.max(1);
    out.reserve(nvox);
    let mut emit = |id: usize| {
        let (sum, c) = t.acc[id];
        if c >= min_pts {
            let c = c as f32;
            out.push([sum[0] / c, sum[1] / c, sum[2] / c]);
        }
    };
    if key_bits + id_bits <= 64 {
        s.keys.clear();
        s.keys.extend(t.cell.iter().enumerate().map(|(id, &c)| (linear(c) << id_bits) | id as u64));
        radix_sort_bits(&mut s.keys, &mut s.tmp, id_bits, key_bits);
        let mask = (1u64 << id_bits) - 1;
        for &k in &s.keys {
            emit((k & mask) as usize);
        }
    } else {
        s.wide.clear();
        s.wide.extend(t.cell.iter().enumerate().map(|(id, &c)| (linear(c), id as u32)));
        s.wide.sort_unstable();
        for &(_, id) in &s.wide {
            emit(id as usize);
        }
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
    let buckets = 1usize << digit;
    let mask = (buckets - 1) as u64;
    // All histograms in one read of the data.
    let mut hist = vec![0u32; buckets * passes as usize];
    for &x in v.iter() {
        for p in 0..passes as usize {
            let d = ((x >> (lo + p as u32 * digit)) & mask) as usize;
            hist[p * buckets + d] += 1;
        }
    }
    tmp.clear();
    tmp.resize(v.len(), 0);
    for p in 0..passes as usize {
        let h = &mut hist[p * buckets..(p + 1) * buckets];
        if h.iter().any(|&c| c as usize == v.len()) {
            continue; // every element has the same digit: this pass would be the identity
        }
        let mut sum = 0u32;
        for c in h.iter_mut() {
            let t = *c;
            *c = sum;
            sum += t;
        }
        let shift = lo + p as u32 * digit;
        for &x in v.iter() {
            let d = ((x >> shift) & mask) as usize;
            tmp[h[d] as usize] = x;
            h[d] += 1;
        }
        std::mem::swap(v, tmp);
    }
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

    #[test]
    fn fast_path_equals_exact_path() {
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
        assert_eq!(fast, exact);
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
    /// dispatched one (the branch-free AVX2 loop here) agree bit for bit: with
    /// and without a pass-through window on each axis, holes, lengths that are
    /// not a multiple of the block or the chunk, a voxel run across chunks, and
    /// an out-of-range point.
    #[test]
    fn portable_and_dispatched_loops_agree() {
        let pts: Vec<[f32; 3]> = (0..50_003).map(|i| {
            let (u, v) = ((i % 250) as f32, (i / 250) as f32);
            if i % 11 == 0 || (i / 7) % 13 == 0 { [f32::NAN; 3] } else { [u * 0.004 - 0.5, v * 0.004 - 0.4, 1.0 + 0.2 * (u * 0.03).cos()] }
        }).collect();
        let vp = VoxelGridParams { leaf: 0.01, min_points_per_voxel: 0 };
        let windows = [Window::FINITE, Window { axis: 0, lo: -0.3, hi: 0.4 }, Window { axis: 1, lo: -0.37, hi: 1e9 }, Window { axis: 2, lo: 1.05, hi: 1.15 }];
        for (w, len) in windows.iter().zip([50_003, 49_999, 1024 * 7 + 5, 3]) {
            let (mut a, mut b) = (VoxelTable::default(), VoxelTable::default());
            let ra = accumulate_cells(&pts[..len], *w, &vp, &mut a);
            let rb = accumulate_cells_portable(&pts[..len], *w, &vp, &mut b);
            assert_eq!(ra, rb, "{w:?}");
            assert_eq!(a.cell, b.cell, "{w:?}");
            assert!(a.acc.iter().zip(&b.acc).all(|(x, y)| x.1 == y.1 && (0..3).all(|k| x.0[k].to_bits() == y.0[k].to_bits())), "{w:?}");
            assert!(len < 100 || a.cell.len() > 500, "{w:?}: {}", a.cell.len());
        }
        // A thousand points in one voxel spanning chunk boundaries.
        let one: Vec<[f32; 3]> = (0..3000).map(|i| [0.001 * (i % 7) as f32, 0.002, 0.003 * (i % 3) as f32]).collect();
        let (mut a, mut b) = (VoxelTable::default(), VoxelTable::default());
        assert_eq!(accumulate_cells(&one, Window::FINITE, &vp, &mut a), accumulate_cells_portable(&one, Window::FINITE, &vp, &mut b));
        assert_eq!((a.cell.len(), a.acc[0].1), (1, 3000));
        assert_eq!(a.acc, b.acc);
        // A kept point beyond the packed cells' range sends both to the exact path.
        let mut far = pts[..2000].to_vec();
        far[1500] = [0.0, 2e5, 1.0];
        let (mut a, mut b) = (VoxelTable::default(), VoxelTable::default());
        assert_eq!(accumulate_cells(&far, Window::FINITE, &vp, &mut a), None);
        assert_eq!(accumulate_cells_portable(&far, Window::FINITE, &vp, &mut b), None);
        // ... but not when the window drops it.
        let w = Window { axis: 1, lo: -1.0, hi: 1.0 };
        assert!(accumulate_cells(&far, w, &vp, &mut a).is_some());
        assert_eq!(accumulate_cells(&far, w, &vp, &mut a), accumulate_cells_portable(&far, w, &vp, &mut b));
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
        assert_eq!(one.len(), two.len());
        assert!(one.len() > 1000);
        for (a, b) in one.iter().zip(&two) {
            assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-5), "{a:?} vs {b:?}");
        }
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
