//! Prediction: MED from the left, up and up-left neighbours (the nearest
//! valid neighbour next to holes), the activity contexts taken from the row
//! above, and the zig-zag mapping of residuals.

use super::rans::PROB_BITS;

/// Activity buckets 0..HOLE_CTX, then two "next to a hole" contexts.
pub(super) const HOLE_CTX: usize = 16;
pub(super) const CONTEXTS: usize = HOLE_CTX + 2;

/// What a row's pixels need from the row above, for a pixel whose left
/// neighbour `a` is valid: the context (as its decoding-table offset), and
/// `b` and `b − c` for MED, zeroed when `b` or `c` is a hole, which makes
/// MED give `a`.
#[derive(Default)]
pub(super) struct RowCtx {
    pub(super) t: Vec<Term>,
}

/// One pixel's [`RowCtx`] terms.
#[derive(Clone, Copy, Default, Debug, PartialEq)]
#[repr(C)]
pub(super) struct Term {
    pub(super) off: u32,
    pub(super) b: i32,
    pub(super) bc: i32,
}

impl RowCtx {
    #[inline(always)]
    fn terms(b: u16, c: u16, d: u16) -> Term {
        let (b, c, d) = (b as i32, c as i32, d as i32);
        let d = if d != 0 { d } else { b };
        let act = (d - b).abs() + 2 * (b - c).abs();
        // bucket(act) from the float's exponent and first mantissa bit.
        let fb = ((act as f32).to_bits() >> 22) as i32 - 254;
        let bucket = if act < 2 { act } else { fb.min(HOLE_CTX as i32 - 1) };
        let valid = b != 0 && c != 0;
        let ctx = if valid { bucket } else { HOLE_CTX as i32 };
        let (b, bc) = if valid { (b, b - c) } else { (0, 0) };
        Term {
            off: (ctx as u32) << PROB_BITS,
            b,
            bc,
        }
    }

    /// Fills the terms of each pixel from the row above, `up` (zeros for the first row).
    #[inline(always)]
    pub(super) fn fill(&mut self, up: &[u16]) {
        self.fill_from(up, 1);
    }

    /// Sizes the terms to `up`, then fills them from pixel `x0` (≥ 1) on: the
    /// ones before are the caller's.
    #[inline(always)]
    fn fill_from(&mut self, up: &[u16], x0: usize) {
        let w = up.len();
        self.t.resize(w, Term::default());
        // x = 0 starts a run: its terms are never used.
        self.t[0] = Self::terms(0, 0, 0);
        if w == 1 {
            return;
        }
        let n = w - 2;
        let it = up[x0 - 1..n]
            .iter()
            .zip(&up[x0..n + 1])
            .zip(&up[x0 + 1..])
            .zip(&mut self.t[x0..n + 1]);
        for (((&c, &b), &d), t) in it {
            *t = Self::terms(b, c, d);
        }
        self.t[w - 1] = Self::terms(up[w - 1], up[w - 2], 0);
    }

    /// [`RowCtx::fill`], eight pixels at a time in 16-bit lanes (see
    /// [`contexts_u16x8`]).
    ///
    /// # Safety
    /// The CPU must have SSSE3 and SSE4.1.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "ssse3,sse4.1")]
    pub(super) unsafe fn fill_u16x8(&mut self, up: &[u16]) {
        use std::arch::x86_64::*;
        self.t.resize(up.len(), Term::default());
        let blocks = up.len().saturating_sub(2) / 8;
        let zero = _mm_setzero_si128();
        let (p, t) = (up.as_ptr(), self.t.as_mut_ptr());
        for i in 0..blocks {
            // SAFETY: x + 9 ≤ 8·blocks + 2 ≤ w: every load, and every store with the 4 bytes it spills, is in bounds.
            let x = 1 + 8 * i;
            let load = |p: *const u16| _mm_loadu_si128(p as *const __m128i);
            let (c, b) = (load(p.add(x - 1)), load(p.add(x)));
            let (ctx, hole) = contexts_u16x8(c, b, load(p.add(x + 1)));
            let (b, c) = (_mm_andnot_si128(hole, b), _mm_andnot_si128(hole, c));
            // Four pixels' Terms from the 32-bit off, b and b − c of each: a
            // 16-byte store each, whose last 4 bytes the next one overwrites
            // (the block's last spills into the next pixel's, written later).
            let store4 = |t: *mut Term, ctx: __m128i, b: __m128i, c: __m128i| {
                let (off, b) = (_mm_slli_epi32::<{ PROB_BITS as i32 }>(_mm_cvtepu16_epi32(ctx)), _mm_cvtepu16_epi32(b));
                let bc = _mm_sub_epi32(b, _mm_cvtepu16_epi32(c));
                let (ob01, ob23) = (_mm_unpacklo_epi32(off, b), _mm_unpackhi_epi32(off, b));
                let (bc01, bc23) = (_mm_unpacklo_epi32(bc, zero), _mm_unpackhi_epi32(bc, zero));
                let store = |i: usize, v: __m128i| _mm_storeu_si128(t.add(i) as *mut __m128i, v);
                store(0, _mm_unpacklo_epi64(ob01, bc01));
                store(1, _mm_unpackhi_epi64(ob01, bc01));
                store(2, _mm_unpacklo_epi64(ob23, bc23));
                store(3, _mm_unpackhi_epi64(ob23, bc23));
            };
            store4(t.add(x), ctx, b, c);
            let high = |v: __m128i| _mm_srli_si128::<8>(v);
            store4(t.add(x + 4), high(ctx), high(b), high(c));
        }
        self.fill_from(up, 1 + 8 * blocks);
    }
}

/// [`RowCtx::terms`]'s context for eight pixels in 16-bit lanes, from the row
/// above's `c`, `b` and `d`, and where `b` or `c` is a hole (all ones). The
/// activity saturates at 65535, and only those below 256 have buckets of
/// their own.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "ssse3,sse4.1")]
#[inline]
unsafe fn contexts_u16x8(
    c: std::arch::x86_64::__m128i,
    b: std::arch::x86_64::__m128i,
    d: std::arch::x86_64::__m128i,
) -> (std::arch::x86_64::__m128i, std::arch::x86_64::__m128i) {
    use std::arch::x86_64::*;
    let zero = _mm_setzero_si128();
    let absdiff = |p: __m128i, q: __m128i| _mm_or_si128(_mm_subs_epu16(p, q), _mm_subs_epu16(q, p));
    let d = _mm_blendv_epi8(d, b, _mm_cmpeq_epi16(d, zero));
    let bc = absdiff(b, c);
    let act = _mm_min_epu16(_mm_adds_epu16(absdiff(d, b), _mm_adds_epu16(bc, bc)), _mm_set1_epi16(255));
    // The bucket of an activity 16·hi + lo below 256: of lo where hi is 0,
    // else of hi (between 16 and 31, plus one from 24).
    let of_lo = _mm_setr_epi8(0, 1, 2, 3, 4, 4, 5, 5, 6, 6, 6, 6, 7, 7, 7, 7);
    let of_hi = _mm_setr_epi8(0, 8, 10, 11, 12, 12, 13, 13, 14, 14, 14, 14, 15, 15, 15, 15);
    let (hi, lo) = (_mm_srli_epi16::<4>(act), _mm_and_si128(act, _mm_set1_epi16(15)));
    let from_24 = _mm_and_si128(_mm_cmpeq_epi16(hi, _mm_set1_epi16(1)), _mm_cmpgt_epi16(lo, _mm_set1_epi16(7)));
    let by_hi = _mm_sub_epi16(_mm_shuffle_epi8(of_hi, hi), from_24);
    let bucket = _mm_blendv_epi8(by_hi, _mm_shuffle_epi8(of_lo, lo), _mm_cmpeq_epi16(hi, zero));
    let hole = _mm_or_si128(_mm_cmpeq_epi16(b, zero), _mm_cmpeq_epi16(c, zero));
    (_mm_blendv_epi8(bucket, _mm_set1_epi16(HOLE_CTX as i16), hole), hole)
}

/// Bits of a context in a [`pack`]ed residual.
pub(super) const CTX_BITS: u32 = 5;

/// A mapped residual (< 2^17) and its context (< 2^CTX_BITS) in one word, so
/// the encoder's passes load, store and keep live one value per symbol.
#[inline(always)]
pub(super) fn pack(m: u32, c: u32) -> u32 {
    (m << CTX_BITS) | c
}

/// The mapped residual and context of a [`pack`]ed word.
#[inline(always)]
pub(super) fn unpack(mc: u32) -> (u32, usize) {
    (mc >> CTX_BITS, (mc & ((1 << CTX_BITS) - 1)) as usize)
}

/// The encoder's [`pack`]ed residual and context of pixel `v`, from its left
/// neighbour `a` (taken as valid) and the row above's `c`, `b`, `d`.
#[inline(always)]
fn packed_residual(c: u16, b: u16, d: u16, a: u16, v: u16) -> u32 {
    let t = RowCtx::terms(b, c, d);
    pack(zigzag(v as i32 - med(a as i32, t.b, t.bc)), t.off >> PROB_BITS)
}

/// The encoder's [`pack`]ed residuals and contexts of row `cur` below `up`,
/// for every pixel as if its left neighbour were valid (the caller redoes
/// run starts), in one pass the compiler vectorizes.
#[inline(always)]
pub(super) fn residual_row(up: &[u16], cur: &[u16], mc: &mut Vec<u32>) {
    residual_row_from(up, cur, mc, 1);
}

/// Sizes `mc` to the row, then fills it from pixel `x0` (≥ 1) on as
/// [`residual_row`] does: the ones before are the caller's.
#[inline(always)]
fn residual_row_from(up: &[u16], cur: &[u16], mc: &mut Vec<u32>, x0: usize) {
    let w = up.len();
    mc.resize(w, 0);
    if w == 1 {
        return;
    }
    let n = w - 2;
    let ins = up[x0 - 1..n]
        .iter()
        .zip(&up[x0..n + 1])
        .zip(&up[x0 + 1..])
        .zip(&cur[x0 - 1..n])
        .zip(&cur[x0..n + 1]);
    for (((((&c, &b), &d), &a), &v), o) in ins.zip(&mut mc[x0..n + 1]) {
        *o = packed_residual(c, b, d, a, v);
    }
    mc[w - 1] = packed_residual(up[w - 2], up[w - 1], 0, cur[w - 2], cur[w - 1]);
}

/// [`residual_row`], eight pixels at a time in 16-bit lanes: twice the lanes
/// of the 32-bit ones the compiler picks, which matters where vectors are 128
/// bits wide (the rover's x86-64-v2). MED needs no wider lanes: `a + b − c`
/// saturated to `0..=65535` is then clamped to `[min(a, b), max(a, b)]`
/// anyway; nor do the contexts ([`contexts_u16x8`]).
///
/// # Safety
/// The CPU must have SSSE3 and SSE4.1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "ssse3,sse4.1")]
pub(super) unsafe fn residual_row_u16x8(up: &[u16], cur: &[u16], mc: &mut Vec<u32>) {
    use std::arch::x86_64::*;
    let w = up.len();
    assert_eq!(cur.len(), w);
    mc.resize(w, 0);
    let blocks = w.saturating_sub(2) / 8;
    let zero = _mm_setzero_si128();
    let (pu, pc, out) = (up.as_ptr(), cur.as_ptr(), mc.as_mut_ptr());
    for i in 0..blocks {
        // SAFETY: x + 9 ≤ 8·blocks + 2 ≤ w: every load and store is in bounds.
        let x = 1 + 8 * i;
        let load = |p: *const u16| _mm_loadu_si128(p as *const __m128i);
        let (c, b, d) = (load(pu.add(x - 1)), load(pu.add(x)), load(pu.add(x + 1)));
        let (a, v) = (load(pc.add(x - 1)), load(pc.add(x)));
        let (ctx, hole) = contexts_u16x8(c, b, d);
        // MED (b = c = 0 next to a hole: then it gives a).
        let (b, c) = (_mm_andnot_si128(hole, b), _mm_andnot_si128(hole, c));
        let p = _mm_subs_epu16(_mm_adds_epu16(a, _mm_subs_epu16(b, c)), _mm_subs_epu16(c, b));
        let pred = _mm_min_epu16(_mm_max_epu16(p, _mm_min_epu16(a, b)), _mm_max_epu16(a, b));
        // pack(zigzag(v − pred), ctx) = |e|·64 − 32·(v < pred) + ctx.
        let below = _mm_subs_epu16(pred, v);
        let mag = _mm_or_si128(_mm_subs_epu16(v, pred), below);
        let not_below = _mm_cmpeq_epi16(below, zero);
        let low = _mm_add_epi16(_mm_slli_epi16::<5>(_mm_xor_si128(not_below, _mm_set1_epi16(-1))), ctx);
        let word = |mag: __m128i, low: __m128i| _mm_add_epi32(_mm_slli_epi32::<6>(_mm_cvtepu16_epi32(mag)), _mm_cvtepi16_epi32(low));
        _mm_storeu_si128(out.add(x) as *mut __m128i, word(mag, low));
        _mm_storeu_si128(out.add(x + 4) as *mut __m128i, word(_mm_srli_si128::<8>(mag), _mm_srli_si128::<8>(low)));
    }
    residual_row_from(up, cur, mc, 1 + 8 * blocks);
}

/// Prediction and context of the first pixel of a valid run starting at
/// `x0` (its left neighbour is a hole or outside): the nearest valid of up,
/// up-left, up-right, else the last valid pixel coded.
#[inline(always)]
pub(super) fn first_prediction(up: &[u16], x0: usize, last: i32) -> (i32, usize) {
    let b = up[x0] as i32;
    let c = if x0 > 0 { up[x0 - 1] as i32 } else { 0 };
    let d = up.get(x0 + 1).map_or(0, |&d| d as i32);
    let pred = if b != 0 {
        b
    } else if c != 0 {
        c
    } else if d != 0 {
        d
    } else {
        last
    };
    (pred, HOLE_CTX + (b == 0) as usize)
}

/// MED: the median of a, b and a + b − c, from a, b and b − c.
#[inline(always)]
pub(super) fn med(a: i32, b: i32, bc: i32) -> i32 {
    a.wrapping_add(bc).max(a.min(b)).min(a.max(b))
}

#[inline(always)]
pub(super) fn zigzag(e: i32) -> u32 {
    ((e << 1) ^ (e >> 31)) as u32
}

#[inline(always)]
pub(super) fn unzigzag(m: u32) -> i32 {
    ((m >> 1) as i32) ^ -((m & 1) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The activity buckets of the first version of the format.
    fn bucket(act: u32) -> i32 {
        if act < 4 {
            return act as i32;
        }
        let l = 31 - act.leading_zeros();
        ((2 * l + ((act >> (l - 1)) & 1)) as i32).min(HOLE_CTX as i32 - 1)
    }

    #[test]
    fn float_bucket_matches_the_integer_one() {
        for b in [1u16, 2, 100, 30000, 65535] {
            for c in (1..=65535u16).step_by(7).chain([b, b.saturating_add(1), 65535]) {
                for d in [0u16, 1, b, b.wrapping_add(3), 65535] {
                    let (bi, ci, di) = (b as i32, c as i32, d as i32);
                    let di = if d != 0 { di } else { bi };
                    let act = (di - bi).unsigned_abs() + 2 * (bi - ci).unsigned_abs();
                    let Term { off, b: bb, bc } = RowCtx::terms(b, c, d);
                    assert_eq!((off >> PROB_BITS) as i32, bucket(act), "{b} {c} {d}");
                    assert_eq!((bb, bc), (bi, bi - ci));
                }
            }
        }
        for act in 0..=3 * 65535u32 {
            let fb = ((act as f32).to_bits() >> 22) as i32 - 254;
            let got = if act < 2 { act as i32 } else { fb.min(HOLE_CTX as i32 - 1) };
            assert_eq!(got, bucket(act), "{act}");
        }
        let hole = Term {
            off: (HOLE_CTX as u32) << PROB_BITS,
            b: 0,
            bc: 0,
        };
        assert_eq!(RowCtx::terms(0, 5, 5), hole);
        assert_eq!(RowCtx::terms(5, 0, 5), hole);
    }

    /// The 16-bit-lane row passes give what the plain ones give, on rows made
    /// of what could break them: holes, the ends of the range (saturation),
    /// small steps, and jumps whose activities pass 256 or saturate; every
    /// width up to five blocks of eight and more, so each tail length runs.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn row_passes_in_16_bit_lanes_match_the_plain_ones() {
        if !(is_x86_feature_detected!("ssse3") && is_x86_feature_detected!("sse4.1")) {
            return;
        }
        let mut x = 0x9e37_79b9u32;
        let mut value = move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let r = (x >> 8) as u16;
            match x % 6 {
                0 => 0,
                1 => 65535 - r % 3,
                2 => 1 + r % 4,
                3 => 30000 + r % 300,
                _ => r,
            }
        };
        let (mut plain, mut lanes) = (Vec::new(), Vec::new());
        let (mut rows, mut rows_lanes) = (RowCtx::default(), RowCtx::default());
        for w in (1..=41).chain([848]) {
            for _ in 0..200 {
                let up: Vec<u16> = (0..w).map(|_| value()).collect();
                let cur: Vec<u16> = (0..w).map(|_| value()).collect();
                residual_row(&up, &cur, &mut plain);
                // SAFETY: the CPU has SSSE3 and SSE4.1 (checked above).
                unsafe { residual_row_u16x8(&up, &cur, &mut lanes) };
                assert_eq!(plain, lanes, "residuals of {up:?} over {cur:?}");
                rows.fill(&up);
                // SAFETY: as above.
                unsafe { rows_lanes.fill_u16x8(&up) };
                assert_eq!(rows.t, rows_lanes.t, "terms of {up:?}");
            }
        }
    }

    #[test]
    fn med_with_zeroed_terms_predicts_the_left_neighbour() {
        for a in [1, 7, 65535] {
            assert_eq!(med(a, 0, 0), a);
        }
        assert_eq!(med(10, 20, 20 - 15), 15);
        assert_eq!(med(10, 20, 20 - 5), 20);
        assert_eq!(med(10, 20, 20 - 30), 10);
    }
}
