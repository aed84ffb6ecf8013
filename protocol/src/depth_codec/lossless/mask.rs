//! The hole mask: valid runs found from validity bit masks, coded as
//! alternating valid/hole run lengths (adaptive Golomb-Rice), and walked row
//! by row by both coders.

use super::bits::{BitReader, BitWriter};
use crate::depth_codec::CodecError;

/// Bits of an escaped run length (runs are ≤ MAX_PIXELS = 2^24).
const RUN_RAW_BITS: u32 = 25;

/// Running-mean Rice parameter for run lengths.
struct RunCtx {
    a: u64,
    n: u64,
}

impl RunCtx {
    /// The smallest k ≤ 24 with n·2^k ≥ a.
    #[inline]
    fn k(&self) -> u32 {
        if self.n >= self.a {
            return 0;
        }
        let k0 = self.a.ilog2() - self.n.ilog2();
        (k0 + ((self.n << k0) < self.a) as u32).min(24)
    }
    #[inline]
    fn update(&mut self, r: u32) {
        self.a += r as u64;
        self.n += 1;
        if self.n >= 32 {
            self.a = (self.a + 1) >> 1;
            self.n >>= 1;
        }
    }
}

fn run_ctxs() -> [RunCtx; 2] {
    [RunCtx { a: 16, n: 1 }, RunCtx { a: 4, n: 1 }]
}

/// Bit i set where `chunk[i]` (≤ 64 values) is non-zero.
#[inline(always)]
fn valid_bits(chunk: &[u16]) -> u64 {
    // SSE2 (part of every x86-64): compare 16 values with zero, pack to bytes, and
    // take their sign bits.
    #[cfg(target_arch = "x86_64")]
    if let Ok(chunk) = <&[u16; 64]>::try_from(chunk) {
        use std::arch::x86_64::{
            __m128i, _mm_cmpeq_epi16, _mm_loadu_si128, _mm_movemask_epi8, _mm_packs_epi16,
            _mm_setzero_si128,
        };
        let mut m = 0u64;
        for (g, v) in chunk.chunks_exact(16).enumerate() {
            // SAFETY: `v` has 16 u16s, so both unaligned 16-byte loads are in
            // bounds; the other calls need SSE2, which every x86-64 has.
            let holes = unsafe {
                let a = _mm_loadu_si128(v.as_ptr() as *const __m128i);
                let b = _mm_loadu_si128(v.as_ptr().add(8) as *const __m128i);
                let z = _mm_setzero_si128();
                _mm_movemask_epi8(_mm_packs_epi16(_mm_cmpeq_epi16(a, z), _mm_cmpeq_epi16(b, z)))
            };
            m |= ((!(holes as u32) & 0xffff) as u64) << (16 * g);
        }
        return m;
    }
    // Elsewhere, the compares vectorize into bytes of 0/1, and a multiply gathers
    // each 8 of them into a byte (bit 8j + 7 − j of 0x0102040810204080 moves byte
    // j's bit to bit 56 + j).
    let mut b = [0u8; 64];
    for (o, &v) in b.iter_mut().zip(chunk) {
        *o = (v != 0) as u8;
    }
    let mut m = 0u64;
    for (g, bytes) in b.chunks_exact(8).enumerate() {
        let x = u64::from_le_bytes(bytes.try_into().unwrap());
        m |= (x.wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * g);
    }
    m
}

/// The valid runs of `img`, as `[start, end)`, from a validity bit mask per
/// 64 pixels (its changes are the run boundaries).
#[inline(always)]
pub(super) fn find_valid_runs(img: &[u16], runs: &mut Vec<(u32, u32)>) {
    runs.clear();
    let (mut start, mut prev) = (0usize, 0u64);
    for (ci, chunk) in img.chunks(64).enumerate() {
        let m = valid_bits(chunk);
        let base = ci * 64;
        let mut t = m ^ ((m << 1) | prev);
        if chunk.len() < 64 {
            t &= (1u64 << chunk.len()) - 1;
        }
        while t != 0 {
            let i = t.trailing_zeros() as usize;
            t &= t - 1;
            if (m >> i) & 1 == 1 {
                start = base + i;
            } else {
                runs.push((start as u32, (base + i) as u32));
            }
        }
        prev = (m >> (chunk.len() - 1)) & 1;
    }
    if prev == 1 {
        runs.push((start as u32, img.len() as u32));
    }
}

/// Writes the hole mask as alternating valid/hole run lengths, starting with a
/// (possibly empty) valid run.
pub(super) fn write_mask(runs: &[(u32, u32)], n: usize, bw: &mut BitWriter) {
    let mut rc = run_ctxs();
    let mut put = |kind: usize, r: u32| {
        bw.rice(r, rc[kind].k(), RUN_RAW_BITS);
        rc[kind].update(r);
    };
    let mut pos = 0u32;
    for (i, &(s, e)) in runs.iter().enumerate() {
        if i == 0 {
            if s > 0 {
                put(0, 0);
                put(1, s);
            }
        } else {
            put(1, s - pos);
        }
        put(0, e - s);
        pos = e;
    }
    if runs.is_empty() {
        put(0, 0);
        put(1, n as u32);
    } else if (pos as usize) < n {
        put(1, n as u32 - pos);
    }
}

/// Reads the hole mask into valid runs; runs must be non-empty (but a
/// leading valid run) and tile the image exactly.
pub(super) fn read_mask(
    br: &mut BitReader,
    n: usize,
    runs: &mut Vec<(u32, u32)>,
) -> Result<(), CodecError> {
    runs.clear();
    let mut rc = run_ctxs();
    let (mut i, mut kind) = (0usize, 0usize);
    while i < n {
        let r = br.rice(rc[kind].k(), RUN_RAW_BITS) as usize;
        rc[kind].update(r as u32);
        if br.overrun() {
            return Err(CodecError::Truncated("hole mask ends early"));
        }
        if r > n - i {
            return Err(CodecError::Corrupt("hole-mask runs exceed the image"));
        }
        if r == 0 && (i > 0 || kind == 1) {
            return Err(CodecError::Corrupt("empty hole-mask run"));
        }
        if kind == 0 && r > 0 {
            runs.push((i as u32, (i + r) as u32));
        }
        i += r;
        kind ^= 1;
    }
    Ok(())
}

/// The next valid run `[x0, x1)` of the row `[rs, re)` (row-relative), from
/// `runs` (sorted, over the whole image) at cursor `j`; `from` is where the
/// row's last run ended (`rs` at the row's start).
#[inline(always)]
pub(super) fn next_run(
    runs: &[(u32, u32)],
    j: &mut usize,
    from: &mut usize,
    re: usize,
    rs: usize,
) -> Option<(usize, usize)> {
    let &(s, e) = runs.get(*j)?;
    let (s, e) = ((s as usize).max(*from), e as usize);
    if s >= re {
        return None;
    }
    if e <= re {
        *j += 1;
    }
    *from = e.min(re);
    Some((s - rs, *from - rs))
}
