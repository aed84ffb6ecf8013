//! The decoder's per-pixel loop ([`Body`]): rANS symbols, escapes and low
//! bits back to residuals, and MED reconstruction of each valid run, row by row.

use super::bits::BitReader;
use super::mask::next_run;
use super::prediction::{first_prediction, med, unzigzag, RowCtx, CONTEXTS, HOLE_CTX};
use super::rans::{E_BIAS_SHIFT, E_FREQ, E_NEEDS_BITS, E_SYM_SHIFT, ESC, LANES, PROB_BITS, PROB_SCALE, RANS_L, SLOT_MASK, SYMBOLS};
use crate::depth_codec::CodecError;

/// How the decoder's per-pixel loop reads the bit stream (its `BITS`), and
/// what the decoding table's entries then hold (see [`E_NEEDS_BITS`]):
/// no bit stream (entries: residuals) …
pub(super) const BITS_NONE: u8 = 0;
/// … only for the symbols of contexts with low bits and escapes (entries:
/// residuals, or [`E_NEEDS_BITS`] + the symbol) …
pub(super) const BITS_SPARSE: u8 = 1;
/// … or for every symbol (entries: symbols).
pub(super) const BITS_EVERY: u8 = 2;

/// Per context, the first symbol that goes to the bit stream (its low bits, or
/// the escape's code): 0 where the context has low bits, else the escape.
/// Where the shift is 0 a symbol is its mapped residual, so the encoder
/// compares residuals with it and the decoder symbols: one rule.
pub(super) fn bits_from(shift: &[u32; 32]) -> [u32; 32] {
    std::array::from_fn(|c| if shift[c] > 0 { 0 } else { ESC })
}

/// How the per-pixel loops (the decoder's, and the encoder's second pass)
/// touch the bit stream, from at most how many of the frame's `symbols` go to
/// it (`reads`: the encoder counts them; the decoder bounds them by the
/// stream's length in bits, as each takes at least one) and the contexts'
/// low-bit shifts. Either side's choice alone (the stream is the same): only
/// the symbols that need it (a rare, well-predicted branch) where at most one
/// symbol in eight does, or where the low-activity half of the contexts,
/// where most pixels of a frame are, has no low bits; else every symbol,
/// unconditionally (a noisy frame's mix of contexts with and without low
/// bits would miss that branch often).
pub(super) fn bit_reads(reads: u64, symbols: u64, shift: &[u32; 32]) -> u8 {
    let any_bits = reads > 0;
    let mode = match any_bits {
        false => BITS_NONE,
        true if reads * 8 <= symbols || shift[..HOLE_CTX / 2].iter().all(|&s| s == 0) => BITS_SPARSE,
        true => BITS_EVERY,
    };
    #[cfg(test)]
    let mode = {
        use super::tests::{CHOSEN_BIT_READS, FORCE_BIT_READS};
        CHOSEN_BIT_READS.with(|c| c.set(mode));
        match FORCE_BIT_READS.with(|f| f.get()) {
            Some(forced) if any_bits => forced,
            _ => mode,
        }
    };
    mode
}

/// The per-pixel part of the decoder.
pub(super) struct Body<'a> {
    pub(super) out: &'a mut [u16],
    pub(super) w: usize,
    pub(super) runs: &'a [(u32, u32)],
    /// Per context, 2^PROB_BITS decoding-table entries indexed by slot.
    pub(super) tab: &'a [u32],
    pub(super) shift: &'a [u32; 32],
    pub(super) rans: &'a [u8],
    /// Read position in `rans`.
    pub(super) rp: usize,
    pub(super) x: [u64; LANES],
    pub(super) zero: &'a [u16],
    pub(super) max: u32,
}

impl Body<'_> {
    #[inline(always)]
    pub(super) fn run_impl<const BITS: u8, const SIMD: bool, const U16X8: bool>(
        &mut self,
        bits: &mut BitReader,
        row: &mut RowCtx,
    ) -> Result<(), CodecError> {
        // A local copy stays in registers.
        let mut br = *bits;
        let w = self.w;
        let h = self.out.len() / w;
        let (rans, max, runs) = (self.rans, self.max, self.runs);
        // Fixed sizes: constant bounds checks, and the shifts on the stack.
        let tab: &[u32; CONTEXTS << PROB_BITS] = self.tab.try_into().unwrap();
        // Per context its shift, and 63 − it for the bit reader.
        let shift: [(u32, u32); 32] = std::array::from_fn(|c| (self.shift[c], 63 - self.shift[c]));
        let mut rp = self.rp;
        let [mut x0, mut x1, mut x2, mut x3] = self.x;
        let (mut last, mut j) = (0i32, 0usize);
        // The residual of the next symbol, from lane state `$x` with the
        // context whose table starts at `off`.
        macro_rules! residual_on {
            ($x:ident, $off:expr) => {{
                let off = $off as usize;
                let e = tab[off | ($x & SLOT_MASK) as usize];
                let mut nx = (e & E_FREQ) as u64 * ($x >> PROB_BITS)
                    + ((e >> E_BIAS_SHIFT) & (PROB_SCALE - 1)) as u64;
                if nx < RANS_L {
                    let Some(b) = rans.get(rp..rp + 4) else {
                        return Err(CodecError::Truncated("rANS stream ends early"));
                    };
                    nx = (nx << 32) | u32::from_le_bytes(b.try_into().unwrap()) as u64;
                    rp += 4;
                }
                $x = nx;
                let r = e as i32 >> E_SYM_SHIFT;
                // BITS_SPARSE: only the symbols that need it read the bit
                // stream (a rare, well-predicted branch); BITS_EVERY: every
                // symbol does (most contexts have low bits: no branch to miss).
                if (BITS == BITS_SPARSE && r < E_NEEDS_BITS + SYMBOLS as i32) || BITS == BITS_EVERY {
                    br.refill();
                    let mut q = if BITS == BITS_EVERY { r as u32 } else { (r - E_NEEDS_BITS) as u32 };
                    if q == ESC {
                        q += br.exp_golomb()?;
                    }
                    let (sh, below) = shift[(off >> PROB_BITS) & 31];
                    unzigzag((q << sh) | br.get_below(sh, below))
                } else {
                    r
                }
            }};
        }
        // The residual of the next symbol (its state is x0); then the states
        // rotate. Four in a row rotate them back, so whole groups of four
        // name their lanes instead (no moves between registers).
        macro_rules! residual {
            ($off:expr) => {{
                let r = residual_on!(x0, $off);
                (x0, x1, x2, x3) = (x1, x2, x3, x0);
                r
            }};
        }
        for y in 0..h {
            let (done, rest) = self.out.split_at_mut(y * w);
            let cur = &mut rest[..w];
            let up: &[u16] = if y == 0 { self.zero } else { &done[(y - 1) * w..] };
            match U16X8 {
                // SAFETY: U16X8 is only set by `run_v2`, which runs on CPUs with SSE4.1.
                #[cfg(target_arch = "x86_64")]
                true => unsafe { row.fill_u16x8(up) },
                _ => row.fill(up),
            }
            let mut valid = 0usize;
            let mut from = y * w;
            while let Some((xs, xe)) = next_run(runs, &mut j, &mut from, y * w + w, y * w) {
                let (pred, ctx) = first_prediction(up, xs, last);
                // `a`, the left neighbour, is the loop's one serial dependency:
                // with SSE4.1 it stays in a vector register, where min and max
                // take one cycle each.
                let mut a = pred.wrapping_add(residual!(ctx << PROB_BITS));
                cur[xs] = a as u16;
                let (outs, terms) = (&mut cur[xs + 1..xe], &row.t[xs + 1..xe]);
                let whole = outs.len() - outs.len() % LANES;
                let (outs4, outs1) = outs.split_at_mut(whole);
                let (terms4, terms1) = terms.split_at(whole);
                // The rest of the run, through the `med_add!` of the path
                // below: whole groups of four name their rANS lanes.
                macro_rules! rest_of_run {
                    () => {{
                        for (o, t) in outs4.chunks_exact_mut(LANES).zip(terms4.chunks_exact(LANES)) {
                            med_add!(&mut o[0], t[0], residual_on!(x0, t[0].off));
                            med_add!(&mut o[1], t[1], residual_on!(x1, t[1].off));
                            med_add!(&mut o[2], t[2], residual_on!(x2, t[2].off));
                            med_add!(&mut o[3], t[3], residual_on!(x3, t[3].off));
                        }
                        for (o, t) in outs1.iter_mut().zip(terms1) {
                            med_add!(o, t, residual!(t.off));
                        }
                    }};
                }
                #[cfg(target_arch = "x86_64")]
                if SIMD {
                    use std::arch::x86_64::*;
                    // SAFETY: SIMD is only set by `run_v2` and `run_v3`, which run on CPUs with SSE4.1.
                    unsafe {
                        let mut av = _mm_cvtsi32_si128(a);
                        macro_rules! med_add {
                            ($o:expr, $t:expr, $e:expr) => {{
                                let e = _mm_cvtsi32_si128($e);
                                let b = _mm_cvtsi32_si128($t.b);
                                let lo = _mm_min_epi32(av, b);
                                let hi = _mm_max_epi32(av, b);
                                let ab = _mm_add_epi32(av, _mm_cvtsi32_si128($t.bc));
                                av = _mm_add_epi32(_mm_min_epi32(_mm_max_epi32(ab, lo), hi), e);
                                *$o = _mm_cvtsi128_si32(av) as u16;
                            }};
                        }
                        rest_of_run!();
                        a = _mm_cvtsi128_si32(av);
                    }
                    last = a;
                    valid += xe - xs;
                    continue;
                }
                macro_rules! med_add {
                    ($o:expr, $t:expr, $e:expr) => {{
                        let e = $e;
                        a = med(a, $t.b, $t.bc).wrapping_add(e);
                        *$o = a as u16;
                    }};
                }
                rest_of_run!();
                last = a;
                valid += xe - xs;
            }
            // Every valid pixel in 1..=max: the row's zeros are its holes.
            // (Two plain reductions: each compiles to a vector loop.)
            let zeros: usize = cur.iter().map(|&v| (v == 0) as usize).sum();
            let top = cur.iter().fold(0u16, |m, &v| m.max(v));
            if top as u32 > max || zeros != w - valid {
                return Err(CodecError::Corrupt("decoded depth out of range"));
            }
            if BITS != BITS_NONE && br.overrun() {
                return Err(CodecError::Truncated("bit stream ends early"));
            }
        }
        self.rp = rp;
        self.x = [x0, x1, x2, x3];
        *bits = br;
        Ok(())
    }
}
