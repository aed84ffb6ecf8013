//! Residual symbols and their entropy coder: the per-context alphabet (with
//! an escape and low bits), frequency normalisation, the choice of the
//! low-bit shift, the rANS encoding constants and the decoding-table entry.

/// Residual symbols per context; the last one escapes to an Exp-Golomb value.
pub(super) const SYMBOLS: usize = 16;
pub(super) const ESC: u32 = SYMBOLS as u32 - 1;
pub(super) const PROB_BITS: u32 = 12;
pub(super) const PROB_SCALE: u32 = 1 << PROB_BITS;
pub(super) const SLOT_MASK: u64 = PROB_SCALE as u64 - 1;
/// Interleaved rANS states.
pub(super) const LANES: usize = 4;
/// rANS states stay in [L, 2^52), renormalising 32 bits at a time. Below
/// 2^52 a 64-bit reciprocal divides exactly by any frequency ≤ 2^12 without
/// a shift.
pub(super) const RANS_L: u64 = 1 << 20;
pub(super) const RANS_TOP: u64 = RANS_L << 32;
/// Largest low-bit shift.
pub(super) const MAX_SHIFT: u32 = 16;
/// Largest mapped residual: |v − pred| ≤ 65535 (the first prediction may be 0).
const MAX_M: u32 = 2 * 65535;
/// Residual histogram: exact bins below EXACT, then one bin per octave.
pub(super) const EXACT: usize = 1024;
pub(super) const HIST: usize = EXACT + 8;
/// Largest shift whose symbol counts the histogram gives exactly (ESC << s ≤ EXACT).
pub(super) const MAX_HIST_SHIFT: u32 = 6;
/// Decoding-table entry: frequency (13 bits) | slot − start (12 bits) | a
/// signed 7-bit field: the residual itself where the symbol is the whole of
/// it (no low bits in its context, not the escape), else [`E_NEEDS_BITS`] +
/// the symbol, which sends the decoder to the bit stream.
pub(super) const E_FREQ: u32 = 0x1fff;
pub(super) const E_BIAS_SHIFT: u32 = 13;
pub(super) const E_SYM_SHIFT: u32 = 25;
/// The field of an entry whose residual needs the bit stream, less its
/// symbol: below every residual a symbol alone gives (|r| ≤ ESC / 2).
pub(super) const E_NEEDS_BITS: i32 = -64;

/// Scales `counts` to frequencies summing to PROB_SCALE, every seen symbol ≥ 1.
pub(super) fn normalize(counts: &[u32; SYMBOLS]) -> [u32; SYMBOLS] {
    let total: u64 = counts.iter().map(|&c| c as u64).sum();
    let mut f = [0u32; SYMBOLS];
    if total == 0 {
        return f;
    }
    for s in 0..SYMBOLS {
        if counts[s] > 0 {
            f[s] = ((counts[s] as u64 * PROB_SCALE as u64 / total) as u32).max(1);
        }
    }
    let sum: i64 = f.iter().map(|&v| v as i64).sum();
    let big = (0..SYMBOLS).max_by_key(|&s| f[s]).unwrap();
    // The largest frequency is ≥ PROB_SCALE/SYMBOLS, far more than the ≤ SYMBOLS units moved here.
    f[big] = (f[big] as i64 + PROB_SCALE as i64 - sum) as u32;
    f
}

/// The low-bit shift with the fewest estimated bits for one context's
/// residual histogram (entropy of the symbols + escape codes + low bits).
pub(super) fn choose_shift(h: &[u32; HIST]) -> u32 {
    let model = ShiftCost::new(h);
    if model.n == 0.0 {
        return 0;
    }
    let mut best = (f64::INFINITY, 0u32);
    for s in 0..=MAX_SHIFT {
        // The low bits alone cost n·s, so once that reaches the best total
        // no larger shift can win: the same choice as trying them all.
        if model.n * s as f64 >= best.0 {
            break;
        }
        let bits = model.bits(s);
        if bits < best.0 {
            best = (bits, s);
        }
    }
    best.1
}

/// The estimated bits of one context's residuals at each low-bit shift.
struct ShiftCost<'a> {
    /// pre[t]: residuals below t, for t ≤ EXACT.
    pre: [u64; EXACT + 1],
    octaves: &'a [u32],
    n: f64,
}

impl ShiftCost<'_> {
    fn new(h: &[u32; HIST]) -> ShiftCost<'_> {
        let mut pre = [0u64; EXACT + 1];
        for m in 0..EXACT {
            pre[m + 1] = pre[m] + h[m] as u64;
        }
        let octaves = &h[EXACT..];
        let n = (pre[EXACT] + octaves.iter().map(|&k| k as u64).sum::<u64>()) as f64;
        ShiftCost { pre, octaves, n }
    }

    /// How many residuals are < t (spread evenly within an octave bin).
    fn cum(&self, t: u64) -> f64 {
        if t <= EXACT as u64 {
            return self.pre[t as usize] as f64;
        }
        let mut acc = self.pre[EXACT] as f64;
        for (i, &k) in self.octaves.iter().enumerate() {
            let lo = (EXACT as u64) << i;
            if t >= 2 * lo {
                acc += k as f64;
            } else {
                acc += k as f64 * (t - lo) as f64 / lo as f64;
                break;
            }
        }
        acc
    }

    /// Symbols' entropy + escape codes + low bits at shift `s` (≥ n·s).
    fn bits(&self, s: u32) -> f64 {
        let n = self.n;
        let mut bits = n * s as f64;
        let mut prev = 0.0;
        for q in 1..=SYMBOLS as u64 {
            let c = if q == SYMBOLS as u64 { n } else { self.cum(q << s) };
            let k = c - prev;
            if k > 0.0 {
                bits += k * (n / k).log2();
            }
            prev = c;
        }
        // Escapes: Exp-Golomb of q − ESC, 2j + 1 bits for q − ESC + 1 in [2^j, 2^(j+1)).
        let mut j = 0u32;
        loop {
            let lo = (ESC as u64 - 1 + (1 << j)) << s;
            if lo > MAX_M as u64 {
                break;
            }
            let hi = (ESC as u64 - 1 + (2 << j)) << s;
            bits += (self.cum(hi) - self.cum(lo)) * (2 * j + 1) as f64;
            j += 1;
        }
        bits
    }
}

/// A symbol's rANS encoding constants: `x / freq` is `mulhi(x, rcp)` for every
/// state below 2^52 (ryg_rans's reciprocal form, without its shift).
#[derive(Clone, Copy, Default)]
pub(super) struct EncSym {
    x_max: u64,
    rcp: u64,
    bias: u64,
    cmpl: u64,
}

impl EncSym {
    pub(super) fn new(start: u32, freq: u32) -> EncSym {
        if freq == 0 {
            return EncSym::default();
        }
        let x_max = ((RANS_L >> PROB_BITS) << 32) * freq as u64;
        let cmpl = (PROB_SCALE - freq) as u64;
        if freq == 1 {
            // mulhi(x, 2^64 − 1) = x − 1; the bias makes up for it.
            return EncSym {
                x_max,
                rcp: u64::MAX,
                bias: (start + PROB_SCALE - 1) as u64,
                cmpl,
            };
        }
        // ceil(2^64 / freq): the error of x·rcp/2^64 is below x/2^64 < 2^-12 ≤ 1/freq.
        let rcp = (1u128 << 64).div_ceil(freq as u128) as u64;
        EncSym {
            x_max,
            rcp,
            bias: start as u64,
            cmpl,
        }
    }
    /// Renormalises `x` into `words` at cursor `nw` if needed (the word is
    /// stored either way; `words` has room), then codes the symbol.
    #[inline(always)]
    pub(super) fn put(&self, x: &mut u64, words: &mut [u32], nw: &mut usize) {
        let mut v = *x;
        words[*nw] = v as u32;
        let out = v >= self.x_max;
        *nw += out as usize;
        v = if out { v >> 32 } else { v };
        // x' = (x / f) · 2^PROB_BITS + x mod f + start, with the division by a reciprocal.
        let q = ((v as u128 * self.rcp as u128) >> 64) as u64;
        *x = v + self.bias + q * self.cmpl;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pruned search picks what trying every shift picks, on histograms
    /// from flat to steep, small and large, with and without escapes.
    #[test]
    fn choose_shift_is_the_best_of_every_shift() {
        let mut x = 12345u64;
        for case in 0..300 {
            let mut h = [0u32; HIST];
            let scale = 1.0 + (case % 40) as f64 * 3.0;
            for _ in 0..(1 + case * 17 % 5000) {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let u = (x >> 11) as f64 / (1u64 << 53) as f64;
                let m = (-(1.0 - u).ln() * scale) as u32;
                let bin = if (m as usize) < EXACT { m as usize } else { (EXACT - 10 + m.ilog2() as usize).min(HIST - 1) };
                h[bin] += 1;
            }
            let model = ShiftCost::new(&h);
            let all = (0..=MAX_SHIFT).map(|s| (model.bits(s), s)).fold((f64::INFINITY, 0), |b, c| if c.0 < b.0 { c } else { b });
            assert_eq!(choose_shift(&h), all.1, "case {case}");
        }
        assert_eq!(choose_shift(&[0; HIST]), 0);
    }

    #[test]
    fn reciprocal_division_is_exact() {
        let mut x = RANS_L;
        for f in (2..PROB_SCALE).step_by(37).chain([2, 3, 4095, 4096]) {
            let s = EncSym::new(0, f);
            for _ in 0..2000 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let v = (x >> 12) % (f as u64 * (1 << 40));
                let q = ((v as u128 * s.rcp as u128) >> 64) as u64;
                assert_eq!(q, v / f as u64, "{v} / {f}");
            }
            let v = f as u64 * (1 << 40) - 1;
            assert_eq!(((v as u128 * s.rcp as u128) >> 64) as u64, v / f as u64);
        }
    }
}
