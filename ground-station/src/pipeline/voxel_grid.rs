//! Voxel-grid down-sampling with PCL `VoxelGrid` semantics: one centroid per
//! occupied voxel, voxel boundaries at `floor(p / leaf)`, output sorted by the
//! linear voxel index computed from the input's bounding box.

use serde::{Deserialize, Serialize};

use super::pass_through::Bounds;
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
    table: VoxelTable,
}

/// Open-addressing map voxel key → dense voxel id, with the per-voxel sums.
#[derive(Debug, Default)]
struct VoxelTable {
    slots: Vec<u64>,
    ids: Vec<u32>,
    key: Vec<u64>,
    sum: Vec<[f32; 3]>,
    count: Vec<u32>,
}

const EMPTY: u64 = u64::MAX;

impl VoxelTable {
    fn clear(&mut self) {
        if self.slots.len() < 1 << 12 {
            self.slots = vec![EMPTY; 1 << 12];
            self.ids = vec![0; 1 << 12];
        } else {
            self.slots.fill(EMPTY);
        }
        self.key.clear();
        self.sum.clear();
        self.count.clear();
    }

    #[inline]
    fn slot_of(key: u64, mask: usize) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 32) as usize & mask
    }

    /// The id of `key`'s voxel, created (with zero sums) if new.
    #[inline]
    fn id(&mut self, key: u64) -> usize {
        let mask = self.slots.len() - 1;
        let mut s = Self::slot_of(key, mask);
        loop {
            let k = self.slots[s];
            if k == key {
                return self.ids[s] as usize;
            }
            if k == EMPTY {
                break;
            }
            s = (s + 1) & mask;
        }
        let id = self.key.len();
        self.slots[s] = key;
        self.ids[s] = id as u32;
        self.key.push(key);
        self.sum.push([0.0; 3]);
        self.count.push(0);
        if self.key.len() * 2 > self.slots.len() {
            self.grow();
        }
        id
    }

    fn grow(&mut self) {
        let cap = self.slots.len() * 2;
        self.slots = vec![EMPTY; cap];
        self.ids = vec![0; cap];
        for (id, &key) in self.key.iter().enumerate() {
            let mut s = Self::slot_of(key, cap - 1);
            while self.slots[s] != EMPTY {
                s = (s + 1) & (cap - 1);
            }
            self.slots[s] = key;
            self.ids[s] = id as u32;
        }
    }
}

/// `floor(v)` as an integer, for |v| < 2^31 (SSE2 has no float floor; this avoids a libm call).
#[inline(always)]
fn ffloor(v: f32) -> i32 {
    let t = v as i32;
    t - ((v < t as f32) as i32)
}

/// Largest cell coordinate magnitude of the fast path: below it, integer cell
/// arithmetic equals PCL's float `floor(p * inv) - min_b` exactly.
const FAST_LIMIT: i32 = 1 << 24;

/// Down-samples `points` (finite; `bounds` their bounding box, as returned by
/// [`super::pass_through::pass_through`], or `None` to compute it) into `out`
/// (cleared first).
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
    let Some(b) = bounds.or_else(|| Bounds::of(points)) else { return Ok(()) };
    if !fast(points, b, params, scratch, out) {
        generic(points, b, params, scratch, out)?;
    }
    Ok(())
}

/// Hash-accumulated voxels for grids under [`FAST_LIMIT`] cells per axis and
/// 2^64 in all; `false` (nothing written) otherwise.
fn fast(points: &[[f32; 3]], b: Bounds, params: &VoxelGridParams, s: &mut VoxelScratch, out: &mut Vec<[f32; 3]>) -> bool {
    let inv = 1.0f32 / params.leaf;
    let lim = FAST_LIMIT as f32;
    let scaled = [b.min[0] * inv, b.min[1] * inv, b.min[2] * inv, b.max[0] * inv, b.max[1] * inv, b.max[2] * inv];
    if points.len() > u32::MAX as usize || scaled.iter().any(|v| !(v.abs() < lim)) {
        return false;
    }
    // floor is monotonic, so these are PCL's min_b / max_b.
    let lo = [ffloor(scaled[0]), ffloor(scaled[1]), ffloor(scaled[2])];
    let hi = [ffloor(scaled[3]), ffloor(scaled[4]), ffloor(scaled[5])];
    let div = [(hi[0] - lo[0] + 1) as u64, (hi[1] - lo[1] + 1) as u64, (hi[2] - lo[2] + 1) as u64];
    let Some(cells) = div[0].checked_mul(div[1]).and_then(|v| v.checked_mul(div[2])) else { return false };
    let (m1, m2) = (div[0], div[0] * div[1]);
    // Sum per voxel in point order; consecutive points of an organized cloud
    // mostly share a voxel, so the last lookup is cached.
    let t = &mut s.table;
    t.clear();
    let mut last = (EMPTY, 0usize);
    for p in points {
        let key = (ffloor(p[0] * inv) - lo[0]) as u64
            + (ffloor(p[1] * inv) - lo[1]) as u64 * m1
            + (ffloor(p[2] * inv) - lo[2]) as u64 * m2;
        if key != last.0 {
            last = (key, t.id(key));
        }
        let sum = &mut t.sum[last.1];
        sum[0] += p[0];
        sum[1] += p[1];
        sum[2] += p[2];
        t.count[last.1] += 1;
    }
    // Voxels in key order.
    let nvox = t.key.len();
    let key_bits = 64 - (cells.max(2) - 1).leading_zeros();
    let id_bits = 64 - (nvox.max(2) as u64 - 1).leading_zeros();
    let min_pts = params.min_points_per_voxel.max(1);
    out.reserve(nvox);
    let mut emit = |id: usize| {
        let c = t.count[id];
        if c >= min_pts {
            let (sum, c) = (t.sum[id], c as f32);
            out.push([sum[0] / c, sum[1] / c, sum[2] / c]);
        }
    };
    if key_bits + id_bits <= 64 {
        s.keys.clear();
        s.keys.extend(t.key.iter().enumerate().map(|(id, &k)| (k << id_bits) | id as u64));
        radix_sort_bits(&mut s.keys, &mut s.tmp, id_bits, key_bits);
        let mask = (1u64 << id_bits) - 1;
        for &k in &s.keys {
            emit((k & mask) as usize);
        }
    } else {
        s.wide.clear();
        s.wide.extend(t.key.iter().enumerate().map(|(id, &k)| (k, id as u32)));
        s.wide.sort_unstable();
        for &(_, id) in &s.wide {
            emit(id as usize);
        }
    }
    true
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
    accumulate(wide.len(), |n| (wide[n].0, wide[n].1 as usize), points, params.min_points_per_voxel.max(1) as usize, out);
    Ok(())
}

/// Walks `(key, point index)` pairs in key order and pushes one centroid per
/// run of equal keys with at least `min_pts` points (float sums, as PCL).
#[inline]
fn accumulate(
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
        // 200 km from the origin at 1 cm: 2e7 cells, beyond the fast path's 2^24.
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
