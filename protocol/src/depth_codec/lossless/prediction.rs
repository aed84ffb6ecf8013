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
        let w = up.len();
        self.t.resize(w, Term::default());
        // x = 0 starts a run: its terms are never used.
        self.t[0] = Self::terms(0, 0, 0);
        if w == 1 {
            return;
        }
        let n = w - 2;
        let it = up[..n]
            .iter()
            .zip(&up[1..n + 1])
            .zip(&up[2..])
            .zip(&mut self.t[1..n + 1]);
        for (((&c, &b), &d), t) in it {
            *t = Self::terms(b, c, d);
        }
        self.t[w - 1] = Self::terms(up[w - 1], up[w - 2], 0);
    }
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

/// The encoder's [`pack`]ed residuals and contexts of row `cur` below `up`,
/// for every pixel as if its left neighbour were valid (the caller redoes
/// run starts), in one pass the compiler vectorizes.
#[inline(always)]
pub(super) fn residual_row(up: &[u16], cur: &[u16], mc: &mut Vec<u32>) {
    let w = up.len();
    mc.resize(w, 0);
    if w == 1 {
        return;
    }
    let n = w - 2;
    let ins = up[..n]
        .iter()
        .zip(&up[1..n + 1])
        .zip(&up[2..])
        .zip(&cur[..n])
        .zip(&cur[1..n + 1]);
    for (((((&uc, &ub), &ud), &a), &v), o) in ins.zip(&mut mc[1..n + 1]) {
        let t = RowCtx::terms(ub, uc, ud);
        *o = pack(zigzag(v as i32 - med(a as i32, t.b, t.bc)), t.off >> PROB_BITS);
    }
    let t = RowCtx::terms(up[w - 1], up[w - 2], 0);
    let m = zigzag(cur[w - 1] as i32 - med(cur[w - 2] as i32, t.b, t.bc));
    mc[w - 1] = pack(m, t.off >> PROB_BITS);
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
