//! The voxel grid's accumulation loop without data-dependent branches, for
//! CPUs with AVX2 (picked at run time; the portable loop in the parent module
//! is the reference and the fallback).
//!
//! Why: the portable loop branches on every point — is it kept, is it still
//! in the current voxel — and on real clouds (holes between valid pixels,
//! a new voxel every 2–10 points) those branches mispredict often enough to
//! cost most of the stage's time. Here each chunk of the cloud goes through
//! three passes that branch only on loop counts:
//! 1. eight points at a time: the window test, the cells and their packed
//!    keys, and the kept points' keys and indices packed together
//!    (`vpermd` by a table of the kept-lane masks);
//! 2. the kept points in order: each is added to the running sum of its run
//!    of equal keys, the sum reset by a mask where a run begins, and every run
//!    written out as it ends (an unconditional store that only advances when a
//!    new run begins);
//! 3. the finished runs: added to the parts ([`Parts::add_runs`]), as the
//!    portable loop does at the end of each run.
//!
//! Runs and sums happen in the same order with the same float operations as
//! the portable loop, so the parts are bit for bit the same
//! (`portable_and_dispatched_loops_agree`).

use std::arch::x86_64::*;

use super::{Parts, Sums, Window, HALF_RANGE};

/// Input points per chunk: the chunk's keys, indices and runs (about 40 KiB) stay in L1/L2.
const CHUNK: usize = 1024;

/// The passes' buffers, reused between calls.
#[derive(Debug, Default)]
pub(super) struct ChunkScratch {
    /// The previous kept point's key, then the chunk's kept points' keys.
    keys: Vec<u64>,
    idx: Vec<u32>,
    /// Per kept point, all ones where it begins a run (its key differs from the one before).
    begins: Vec<u64>,
    /// Per run of the chunk, its sums so far and one past its last point's position.
    run_sum: Vec<[f32; 4]>,
    run_end: Vec<u32>,
}

/// For each 8-bit mask of kept lanes, the kept lanes' numbers first (in order).
static PACK8: [[u8; 8]; 256] = pack8();
/// For each 4-bit mask of kept 64-bit lanes, the kept lanes' 32-bit halves first.
static PACK4: [[u32; 8]; 16] = pack4();

const fn pack8() -> [[u8; 8]; 256] {
    let mut t = [[0u8; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut j, mut n) = (0, 0);
        while j < 8 {
            if m & (1 << j) != 0 {
                t[m][n] = j as u8;
                n += 1;
            }
            j += 1;
        }
        m += 1;
    }
    t
}

const fn pack4() -> [[u32; 8]; 16] {
    let mut t = [[0u32; 8]; 16];
    let mut m = 0;
    while m < 16 {
        let (mut j, mut n) = (0, 0);
        while j < 4 {
            if m & (1 << j) != 0 {
                t[m][2 * n] = 2 * j as u32;
                t[m][2 * n + 1] = 2 * j as u32 + 1;
                n += 1;
            }
            j += 1;
        }
        m += 1;
    }
    t
}

/// [`super::accumulate_runs_body`] of the points `window` keeps, then
/// [`Parts::finish`]: the same parts bit for bit.
///
/// # Safety
/// The CPU must support AVX2 (and so SSE4.1) and POPCNT.
#[target_feature(enable = "avx2,sse4.1,popcnt")]
pub(super) unsafe fn accumulate_runs(points: &[[f32; 3]], window: Window, inv: f32, parts: &mut Parts) -> Option<usize> {
    match window.axis {
        0 => accumulate::<0>(points, window, inv, parts),
        1 => accumulate::<1>(points, window, inv, parts),
        _ => accumulate::<2>(points, window, inv, parts),
    }
}

#[target_feature(enable = "avx2,sse4.1,popcnt")]
unsafe fn accumulate<const AXIS: usize>(points: &[[f32; 3]], window: Window, inv: f32, parts: &mut Parts) -> Option<usize> {
    parts.clear();
    let mut s = std::mem::take(&mut parts.chunk);
    // Room for a whole chunk plus one block's spill of the unconditional stores.
    s.keys.resize(1 + CHUNK + 8, 0);
    s.idx.resize(CHUNK + 8, 0);
    s.begins.resize(CHUNK + 4, 0);
    s.run_sum.resize(CHUNK + 1, [0.0; 4]);
    s.run_end.resize(CHUNK + 1, 0);
    let mut kept = 0usize;
    let mut out_of_range = false;
    // The open run: its sums and its points in earlier chunks (carried from
    // chunk to chunk); its key is `s.keys[0]`.
    let mut acc = _mm_setzero_ps();
    let mut open_count = 0u32;
    for (c, chunk) in points.chunks(CHUNK).enumerate() {
        let base = c * CHUNK;
        // Pass 1: keys and indices of the kept points.
        let (n, oor) = pack_kept::<AXIS>(chunk, base, window, inv, &mut s.keys[1..], &mut s.idx, &mut parts.lo, &mut parts.hi);
        kept += n;
        out_of_range |= oor;
        if n == 0 {
            continue;
        }
        if kept == n {
            s.keys[0] = s.keys[1]; // the first kept point opens the first run
        }
        // Where runs begin, four keys at a time against the key before each.
        let (keys, begins) = (s.keys.as_ptr(), s.begins.as_mut_ptr());
        for i in (0..n).step_by(4) {
            let same = _mm256_cmpeq_epi64(_mm256_loadu_si256(keys.add(1 + i) as *const __m256i), _mm256_loadu_si256(keys.add(i) as *const __m256i));
            _mm256_storeu_si256(begins.add(i) as *mut __m256i, _mm256_xor_si256(same, _mm256_set1_epi32(-1)));
        }
        // Pass 2: the running sum of each run, reset by the mask where one
        // begins. Slot r holds the current run's sums and end; a new run moves
        // r on, and the slot keeps the finished run. Slot 0 starts as the open run.
        let (run_sum, run_end) = (s.run_sum.as_mut_ptr(), s.run_end.as_mut_ptr());
        _mm_storeu_ps(run_sum as *mut f32, acc);
        *run_end = 0;
        let mut r = 0usize;
        let mut step = |j: usize, v: __m128| {
            let m = begins.add(j) as *const f32;
            r += (*(m as *const u32) & 1) as usize;
            acc = _mm_add_ps(_mm_andnot_ps(_mm_broadcast_ss(&*m), acc), v);
            // SAFETY of the stores: r ≤ j + 1 ≤ CHUNK.
            _mm_storeu_ps(run_sum.add(r) as *mut f32, acc);
            *run_end.add(r) = j as u32 + 1;
        };
        // A point is loaded as 16 bytes, its x, y, z and the next point's x
        // (a lane that is summed but never read): one load, not three. The
        // cloud's last point has nothing after it and is loaded apart.
        let idx = &s.idx[..n];
        let at_end = base + chunk.len() == points.len() && idx[n - 1] as usize == points.len() - 1;
        for (j, &i) in idx[..n - at_end as usize].iter().enumerate() {
            step(j, _mm_loadu_ps(points.as_ptr().add(i as usize) as *const f32));
        }
        if at_end {
            let p = points.as_ptr().add(points.len() - 1) as *const f32;
            step(n - 1, _mm_insert_ps::<0x20>(_mm_castpd_ps(_mm_load_sd(p as *const f64)), _mm_load_ss(p.add(2))));
        }
        // Pass 3: the runs that ended in this chunk, into the parts (a run's
        // key is its last point's; slot 0 also has the open run's earlier points).
        let (run_sum, run_end, keys) = (&s.run_sum[..=r], &s.run_end[..=r], &s.keys[..=n]);
        let count = |j: usize| if j == 0 { open_count + run_end[0] } else { run_end[j] - run_end[j - 1] };
        parts.add_runs((0..r).map(|j| (keys[run_end[j] as usize], Sums { xyz: [run_sum[j][0], run_sum[j][1], run_sum[j][2]], count: count(j) })));
        open_count = count(r);
        s.keys[0] = s.keys[n];
    }
    if kept > 0 {
        let mut sum = [0f32; 4];
        _mm_storeu_ps(sum.as_mut_ptr(), acc);
        parts.add_runs(std::iter::once((s.keys[0], Sums { xyz: [sum[0], sum[1], sum[2]], count: open_count })));
    }
    parts.finish();
    parts.chunk = s;
    (!out_of_range && kept <= u32::MAX as usize).then_some(kept)
}

/// Pass 1 over one chunk: writes the packed cell key and the index (`base` +
/// position) of every point the window keeps, in order, to the front of
/// `keys` and `idx` (each at least `chunk.len() + 8` long), and lowers `lo` and
/// raises `hi` to the kept cells' packed coordinates. Returns how many, and
/// whether a kept point's cell is beyond ±[`HALF_RANGE`] (then the bounds are
/// meaningless).
#[target_feature(enable = "avx2,sse4.1,popcnt")]
unsafe fn pack_kept<const AXIS: usize>(
    chunk: &[[f32; 3]],
    base: usize,
    w: Window,
    inv: f32,
    keys: &mut [u64],
    idx: &mut [u32],
    cell_lo: &mut [u32; 3],
    cell_hi: &mut [u32; 3],
) -> (usize, bool) {
    debug_assert!(keys.len() >= chunk.len() + 8 && idx.len() >= chunk.len() + 8);
    let abs = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let inf = _mm256_set1_ps(f32::INFINITY);
    let (lo, hi) = (_mm256_set1_ps(w.lo), _mm256_set1_ps(w.hi));
    let vinv = _mm256_set1_ps(inv);
    let half = _mm256_set1_epi32(HALF_RANGE);
    let m21 = _mm256_set1_epi32((1 << 21) - 1);
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let mut n = 0usize;
    let mut oor = _mm256_setzero_si256();
    // Per lane, the kept cells' lowest and highest packed coordinates.
    let mut vlo = [_mm256_set1_epi32(-1); 3];
    let mut vhi = [_mm256_setzero_si256(); 3];
    let blocks = chunk.len() / 8;
    // The last partial block goes through the same code from a NaN-padded copy
    // (NaN is never kept, so its lanes are never written).
    let mut tail = [[f32::NAN; 3]; 8];
    let rest = &chunk[blocks * 8..];
    tail[..rest.len()].copy_from_slice(rest);
    for b in 0..blocks + (!rest.is_empty()) as usize {
        let p = if b < blocks { chunk.as_ptr().add(b * 8) as *const f32 } else { tail.as_ptr() as *const f32 };
        // Eight x, y, z from x0 y0 z0 x1 … z7 (the AoS-to-SoA shuffle of Intel's 3-D vector guide).
        let m03 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(p)), _mm_loadu_ps(p.add(12)));
        let m14 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(p.add(4))), _mm_loadu_ps(p.add(16)));
        let m25 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(p.add(8))), _mm_loadu_ps(p.add(20)));
        let xy = _mm256_shuffle_ps::<0b10_01_11_10>(m14, m25);
        let yz = _mm256_shuffle_ps::<0b01_00_10_01>(m03, m14);
        let x = _mm256_shuffle_ps::<0b10_00_11_00>(m03, xy);
        let y = _mm256_shuffle_ps::<0b11_01_10_00>(yz, xy);
        let z = _mm256_shuffle_ps::<0b11_00_11_01>(yz, m25);
        let finite = |v: __m256| _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(v, abs), inf);
        let a = match AXIS {
            0 => x,
            1 => y,
            _ => z,
        };
        let inside = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(a, lo), _mm256_cmp_ps::<_CMP_LE_OQ>(a, hi));
        let keep = _mm256_and_ps(_mm256_and_ps(finite(x), finite(y)), _mm256_and_ps(finite(z), inside));
        let mask = _mm256_movemask_ps(keep) as usize;
        if mask == 0 {
            continue;
        }
        // Cells: floor(p · inv).
        let fx = _mm256_floor_ps(_mm256_mul_ps(x, vinv));
        let fy = _mm256_floor_ps(_mm256_mul_ps(y, vinv));
        let fz = _mm256_floor_ps(_mm256_mul_ps(z, vinv));
        // Cells offset by HALF_RANGE: in range exactly when no bit above the 21st
        // is set (below −HALF_RANGE the sum is negative; cvtt gives i32::MIN
        // beyond ±2^31, and that too sets high bits).
        let cell = |f: __m256| _mm256_add_epi32(_mm256_cvttps_epi32(f), half);
        let (ux, uy, uz) = (cell(fx), cell(fy), cell(fz));
        let high = _mm256_andnot_si256(m21, _mm256_or_si256(ux, _mm256_or_si256(uy, uz)));
        oor = _mm256_or_si256(oor, _mm256_andnot_si256(_mm256_cmpeq_epi32(high, _mm256_setzero_si256()), _mm256_castps_si256(keep)));
        let kept = _mm256_castps_si256(keep);
        for (k, u) in [ux, uy, uz].into_iter().enumerate() {
            vlo[k] = _mm256_min_epu32(vlo[k], _mm256_or_si256(u, _mm256_xor_si256(kept, _mm256_set1_epi32(-1))));
            vhi[k] = _mm256_max_epu32(vhi[k], _mm256_and_si256(u, kept));
        }
        // Out-of-range cells alias here, as in the portable loop; the flag discards the result.
        let (ux, uy, uz) = (_mm256_and_si256(ux, m21), _mm256_and_si256(uy, m21), _mm256_and_si256(uz, m21));
        // The 63-bit keys x | y << 21 | z << 42 as their low and high 32-bit halves,
        // the 64-bit quarters put in the order (0, 2, 1, 3) so that the in-lane
        // unpacks give the keys of points 0–3 and 4–7.
        let lo32 = _mm256_or_si256(ux, _mm256_slli_epi32::<21>(uy));
        let hi32 = _mm256_or_si256(_mm256_srli_epi32::<11>(uy), _mm256_slli_epi32::<10>(uz));
        let (lo32, hi32) = (_mm256_permute4x64_epi64::<0b11_01_10_00>(lo32), _mm256_permute4x64_epi64::<0b11_01_10_00>(hi32));
        let (k_lo, k_hi) = (_mm256_unpacklo_epi32(lo32, hi32), _mm256_unpackhi_epi32(lo32, hi32));
        // Kept lanes first, stored at n; the stores run up to 8 past the count.
        let order = _mm256_cvtepu8_epi32(_mm_loadl_epi64(PACK8[mask].as_ptr() as *const __m128i));
        let ids = _mm256_add_epi32(_mm256_set1_epi32((base + b * 8) as i32), lanes);
        _mm256_storeu_si256(idx.as_mut_ptr().add(n) as *mut __m256i, _mm256_permutevar8x32_epi32(ids, order));
        let (ml, mh) = (mask & 15, mask >> 4);
        let pl = _mm256_loadu_si256(PACK4[ml].as_ptr() as *const __m256i);
        _mm256_storeu_si256(keys.as_mut_ptr().add(n) as *mut __m256i, _mm256_permutevar8x32_epi32(k_lo, pl));
        let nl = ml.count_ones() as usize;
        let ph = _mm256_loadu_si256(PACK4[mh].as_ptr() as *const __m256i);
        _mm256_storeu_si256(keys.as_mut_ptr().add(n + nl) as *mut __m256i, _mm256_permutevar8x32_epi32(k_hi, ph));
        n += mask.count_ones() as usize;
    }
    for k in 0..3 {
        let (mut l, mut h) = ([0u32; 8], [0u32; 8]);
        _mm256_storeu_si256(l.as_mut_ptr() as *mut __m256i, vlo[k]);
        _mm256_storeu_si256(h.as_mut_ptr() as *mut __m256i, vhi[k]);
        cell_lo[k] = l.into_iter().fold(cell_lo[k], u32::min);
        cell_hi[k] = h.into_iter().fold(cell_hi[k], u32::max);
    }
    (n, _mm256_testz_si256(oor, oor) == 0)
}
