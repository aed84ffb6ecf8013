//! The hole mask: valid runs found from validity bit masks, coded row by
//! row against the row above (CCITT T.6's two-dimensional modes, with
//! adaptive Golomb-Rice counts and run lengths) or, where that is longer, as
//! alternating valid/hole run lengths; and walked row by row by both coders.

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

/// How many pixels the valid `runs` cover (the coders' symbols).
pub(super) fn valid_pixels(runs: &[(u32, u32)]) -> usize {
    runs.iter().map(|&(a, b)| (b - a) as usize).sum()
}

/// Coding modes of a row's transitions against the row above's (CCITT T.6's
/// two-dimensional modes): where the row above changes in the same way
/// within ±3 pixels (vertical), past a pair of its changes (pass), or two
/// run lengths (horizontal). Rows of a depth image repeat the holes of the
/// row above, a pixel or two off, so most changes are `Vertical(0)`.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    Pass,
    Vertical(i32),
    /// Followed by two run lengths: up to the next change, and the one after it.
    Horizontal,
}

/// Largest offset of [`Mode::Vertical`].
const MAX_VERTICAL: i32 = 3;

/// Prefix codes (value, length) of the modes that end a run of `Vertical(0)`.
const EVENT_CODES: [(Mode, u32, u32); 8] = [
    (Mode::Vertical(1), 0b00, 2),
    (Mode::Vertical(-1), 0b01, 2),
    (Mode::Horizontal, 0b100, 3),
    (Mode::Pass, 0b101, 3),
    (Mode::Vertical(2), 0b1100, 4),
    (Mode::Vertical(-2), 0b1101, 4),
    (Mode::Vertical(3), 0b1110, 4),
    (Mode::Vertical(-3), 0b1111, 4),
];

/// Adaptive contexts of the mode stream: the runs of `Vertical(0)` (coded as
/// one count before each other mode, and a last count) and the horizontal
/// runs by colour (0 valid, 1 hole).
struct ModeCtx {
    v0: RunCtx,
    runs: [RunCtx; 2],
}

impl ModeCtx {
    fn new() -> ModeCtx {
        ModeCtx { v0: RunCtx { a: 8, n: 1 }, runs: run_ctxs() }
    }
}

/// The changes of the row above that the next change of this row is coded
/// against: `b1`, its first change after `a0` that turns to the colour this
/// row's next change turns to (changes alternate, even ones turning valid),
/// and `b2`, the change after it; `w` stands for none. `jr` is a cursor into
/// `up` that only moves forward along the row.
#[inline]
fn reference(up: &[u32], jr: &mut usize, a0: i64, next_change: usize, w: u32) -> (i64, i64) {
    while *jr < up.len() && up[*jr] as i64 <= a0 {
        *jr += 1;
    }
    let j = *jr + ((*jr ^ next_change) & 1);
    let at = |j: usize| up.get(j).map_or(w, |&p| p) as i64;
    (at(j), at(j + 1))
}

/// The colour (0 valid, 1 hole) of the pixels before change `ic` of a row.
#[inline]
fn colour_before(ic: usize) -> usize {
    1 - (ic & 1)
}

/// The positions in `[0, w)` where row `[rs, rs + w)` changes between hole
/// and valid (a hole before the row's first pixel), from the image's valid
/// `runs` at cursor `j`.
fn row_changes(runs: &[(u32, u32)], j: &mut usize, rs: u32, w: u32, out: &mut Vec<u32>) {
    out.clear();
    let re = rs + w;
    while let Some(&(s, e)) = runs.get(*j) {
        if s >= re {
            break;
        }
        out.push(s.max(rs) - rs);
        if e < re {
            out.push(e - rs);
            *j += 1;
        } else {
            if e == re {
                *j += 1;
            }
            break;
        }
    }
}

/// Writes the hole mask of an image `w` pixels wide with valid `runs` (of
/// [`find_valid_runs`]; `n` pixels in all), row by row, each row's changes in
/// [`Mode`]s against the row above's (the first against a row of holes).
fn write_row_modes(runs: &[(u32, u32)], w: usize, n: usize, bw: &mut BitWriter) {
    let mut ctx = ModeCtx::new();
    let mut v0 = 0u32;
    let (mut up, mut cur) = (Vec::new(), Vec::new());
    let mut j = 0usize;
    let w32 = w as u32;
    for y in 0..n.checked_div(w).unwrap_or(0) {
        row_changes(runs, &mut j, (y * w) as u32, w32, &mut cur);
        let (mut a0, mut ic, mut jr) = (-1i64, 0usize, 0usize);
        while a0 < w as i64 {
            let (b1, b2) = reference(&up, &mut jr, a0, ic, w32);
            let a1 = cur.get(ic).map_or(w32, |&p| p) as i64;
            let mut h_runs = [0u32; 2];
            let mode = if b2 < a1 {
                a0 = b2;
                Mode::Pass
            } else if (a1 - b1).abs() <= MAX_VERTICAL as i64 {
                (a0, ic) = (a1, ic + 1);
                Mode::Vertical((a1 - b1) as i32)
            } else {
                let a2 = cur.get(ic + 1).map_or(w32, |&p| p) as i64;
                h_runs = [(a1 - a0.max(0)) as u32, (a2 - a1) as u32];
                (a0, ic) = (a2, ic + 2);
                Mode::Horizontal
            };
            if mode == Mode::Vertical(0) {
                v0 += 1;
                continue;
            }
            bw.rice(v0, ctx.v0.k(), RUN_RAW_BITS);
            ctx.v0.update(v0);
            v0 = 0;
            let &(_, c, len) = EVENT_CODES.iter().find(|e| e.0 == mode).expect("every mode but Vertical(0) has a code");
            bw.put(c, len);
            if mode == Mode::Horizontal {
                // ic has moved past both changes: the first run has the colour before ic − 2.
                for (k, r) in [colour_before(ic - 2), 1 - colour_before(ic - 2)].into_iter().zip(h_runs) {
                    bw.rice(r, ctx.runs[k].k(), RUN_RAW_BITS);
                    ctx.runs[k].update(r);
                }
            }
        }
        std::mem::swap(&mut up, &mut cur);
    }
    if v0 > 0 {
        bw.rice(v0, ctx.v0.k(), RUN_RAW_BITS);
    }
}

/// Reads the next [`Mode`] of the stream [`write_mask`] writes; `pending` is
/// what is left of the current run of `Vertical(0)` (`None`: its count is next).
#[inline]
fn read_mode(br: &mut BitReader, ctx: &mut ModeCtx, pending: &mut Option<u32>) -> Mode {
    let left = match *pending {
        Some(p) => p,
        None => {
            let r = br.rice(ctx.v0.k(), RUN_RAW_BITS);
            ctx.v0.update(r);
            r
        }
    };
    if left > 0 {
        *pending = Some(left - 1);
        return Mode::Vertical(0);
    }
    *pending = None;
    br.refill();
    // EVENT_CODES in order: 0x (2 bits), 10x (3 bits), 11xx (4 bits).
    let i = match br.get(2) {
        c @ (0 | 1) => c,
        2 => 2 + br.get(1),
        _ => 4 + br.get(2),
    };
    EVENT_CODES[i as usize].0
}

/// Appends a decoded change `a` of a row `w` wide after `a0`, the last one
/// (`w` itself means the row has no more).
#[inline]
fn push_change(cur: &mut Vec<u32>, a0: i64, a: i64, w: usize) -> Result<(), CodecError> {
    if a <= a0 || a > w as i64 {
        return Err(CodecError::Corrupt("hole-mask change outside its row"));
    }
    if a < w as i64 {
        cur.push(a as u32);
    }
    Ok(())
}

/// Reads what [`write_row_modes`] writes, for an image `w` pixels wide (`n`
/// pixels in all), into its valid runs as [`find_valid_runs`] gives them
/// (non-empty, sorted, a run that ends a row joined to one that starts the next).
fn read_row_modes(
    br: &mut BitReader,
    w: usize,
    n: usize,
    runs: &mut Vec<(u32, u32)>,
) -> Result<(), CodecError> {
    runs.clear();
    let mut ctx = ModeCtx::new();
    let mut pending = None;
    let (mut up, mut cur) = (Vec::new(), Vec::new());
    let w32 = w as u32;
    for y in 0..n.checked_div(w).unwrap_or(0) {
        cur.clear();
        let (mut a0, mut ic, mut jr) = (-1i64, 0usize, 0usize);
        // Every mode moves a0 on (checked), so a row takes at most w + 1 modes.
        while a0 < w as i64 {
            let (b1, b2) = reference(&up, &mut jr, a0, ic, w32);
            match read_mode(br, &mut ctx, &mut pending) {
                Mode::Pass => {
                    if b2 >= w as i64 {
                        return Err(CodecError::Corrupt("hole-mask pass beyond the row"));
                    }
                    a0 = b2;
                }
                Mode::Vertical(v) => {
                    let a1 = b1 + v as i64;
                    push_change(&mut cur, a0, a1, w)?;
                    (a0, ic) = (a1, ic + 1);
                }
                Mode::Horizontal => {
                    let mut r = [0u32; 2];
                    for (k, r) in [colour_before(ic), 1 - colour_before(ic)].into_iter().zip(&mut r) {
                        *r = br.rice(ctx.runs[k].k(), RUN_RAW_BITS);
                        ctx.runs[k].update(*r);
                    }
                    let a1 = a0.max(0) + r[0] as i64;
                    push_change(&mut cur, a0, a1, w)?;
                    a0 = a1;
                    let a2 = a1 + r[1] as i64;
                    if a1 == w as i64 && r[1] == 0 {
                        break; // the row ended in the first run
                    }
                    push_change(&mut cur, a0, a2, w)?;
                    (a0, ic) = (a2, ic + 2);
                }
            }
            if br.overrun() {
                return Err(CodecError::Truncated("hole mask ends early"));
            }
        }
        // Even changes turn valid, odd ones back to holes; an odd count leaves the row's end valid.
        let rs = (y * w) as u32;
        for pair in cur.chunks(2) {
            let (s, e) = (rs + pair[0], rs + pair.get(1).map_or(w32, |&e| e));
            match runs.last_mut() {
                Some(last) if last.1 == s => last.1 = e,
                _ => runs.push((s, e)),
            }
        }
        std::mem::swap(&mut up, &mut cur);
    }
    if pending.is_some_and(|p| p > 0) {
        return Err(CodecError::Corrupt("hole-mask modes exceed the image"));
    }
    Ok(())
}

/// Writes the hole mask as alternating valid/hole run lengths, starting with a
/// (possibly empty) valid run (the code for masks whose rows do not repeat
/// the row above, such as scattered dropouts).
fn write_run_lengths(runs: &[(u32, u32)], n: usize, bw: &mut BitWriter) {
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

/// Reads what [`write_run_lengths`] writes into valid runs; runs must be
/// non-empty (but a leading valid run) and tile the image exactly.
fn read_run_lengths(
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

/// Writes the hole mask of an image `w` pixels wide with valid `runs` (of
/// [`find_valid_runs`]; `n` pixels in all): one bit for the code, then the
/// mask in the shorter of the two, [`write_row_modes`] (rows that repeat the
/// row above, as real depth holes do) or [`write_run_lengths`] (scattered
/// dropouts, where the row above tells little).
pub(super) fn write_mask(runs: &[(u32, u32)], w: usize, n: usize, bw: &mut BitWriter) {
    // `bw` starts empty (the mask is a stream of its own), so either code can fill it.
    debug_assert!(bw.out.is_empty() && bw.n == 0);
    let mut lengths = BitWriter::default();
    lengths.put(0, 1);
    write_run_lengths(runs, n, &mut lengths);
    bw.put(1, 1);
    write_row_modes(runs, w, n, bw);
    let bits = |b: &BitWriter| b.out.len() * 8 + b.n as usize;
    if bits(&lengths) < bits(bw) {
        std::mem::swap(bw, &mut lengths);
    }
}

/// Reads the hole mask [`write_mask`] writes into valid runs, as
/// [`find_valid_runs`] gives them.
pub(super) fn read_mask(
    br: &mut BitReader,
    w: usize,
    n: usize,
    runs: &mut Vec<(u32, u32)>,
) -> Result<(), CodecError> {
    br.refill();
    if br.get(1) == 1 {
        read_row_modes(br, w, n, runs)
    } else {
        read_run_lengths(br, n, runs)
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Masks of `w`-wide images from a seeded generator: blobs of holes that
    /// drift from row to row (the common case), plus noise, full and empty rows.
    fn masks() -> Vec<(usize, Vec<u16>)> {
        let mut x = 0x2545_f491u32;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        let mut out = Vec::new();
        for (w, h) in [(1, 7), (2, 5), (5, 1), (64, 3), (65, 9), (97, 40), (640, 48)] {
            let mut img = vec![1u16; w * h];
            let (mut c, mut r) = ((rnd() as usize) % w, 1 + (rnd() as usize) % 8);
            for y in 0..h {
                c = (c + 2 * w + (rnd() % 5) as usize - 2) % w;
                r = (r + (rnd() % 3) as usize).saturating_sub(1).max(1);
                for x in 0..w {
                    let hole = (x + w - c) % w < r || rnd() % 23 == 0 || y % 11 == 5 || (y % 13 == 7 && x > w / 2);
                    if hole {
                        img[y * w + x] = 0;
                    }
                }
                if y % 17 == 3 {
                    img[y * w..(y + 1) * w].fill(1);
                }
            }
            out.push((w, img.clone()));
            out.push((w, img.iter().map(|&v| 1 - v).collect()));
        }
        out.push((3, vec![0; 12]));
        out.push((3, vec![1; 12]));
        out.push((4, vec![]));
        out
    }

    fn write(img: &[u16], w: usize) -> (Vec<(u32, u32)>, Vec<u8>) {
        let mut runs = Vec::new();
        find_valid_runs(img, &mut runs);
        let mut bw = BitWriter::default();
        write_mask(&runs, w, img.len(), &mut bw);
        (runs, bw.finish())
    }

    /// Every mask reads back as the very runs `find_valid_runs` gives, using
    /// every byte of its stream, in each of the two codes and as `write_mask`
    /// chooses (which takes each code on some of them).
    #[test]
    fn masks_round_trip() {
        let (mut changes, mut chosen) = (0, [0; 2]);
        for (w, img) in masks() {
            let (runs, bytes) = write(&img, w);
            chosen[(bytes.first().copied().unwrap_or(0) >> 7) as usize] += 1;
            let mut rows = BitWriter::default();
            rows.put(1, 1);
            write_row_modes(&runs, w, img.len(), &mut rows);
            let mut lengths = BitWriter::default();
            lengths.put(0, 1);
            write_run_lengths(&runs, img.len(), &mut lengths);
            // (Run lengths of an empty image write a pair the reader never needs; it is never chosen.)
            let streams = if img.is_empty() { vec![bytes, rows.finish()] } else { vec![bytes, rows.finish(), lengths.finish()] };
            for bytes in streams {
                let mut br = BitReader::new(&bytes);
                let mut back = Vec::new();
                read_mask(&mut br, w, img.len(), &mut back).unwrap();
                assert_eq!(back, runs, "w {w}");
                assert_eq!(br.pos().div_ceil(8) as usize, bytes.len(), "w {w}");
            }
            changes += runs.len();
        }
        assert!(changes > 1000, "{changes}");
        assert!(chosen[0] > 0 && chosen[1] > 0, "{chosen:?}");
    }

    /// Drifting holes cost far less than a run length per change would.
    #[test]
    fn rows_like_the_row_above_are_cheap() {
        let (w, h) = (640, 480);
        let img: Vec<u16> = (0..w * h).map(|i| ((i % w) / 40 + (i / w) / 60) as u16 % 2).collect();
        let (runs, bytes) = write(&img, w);
        assert!(runs.len() > 3000);
        assert!(bytes.len() * 8 < runs.len(), "{} bytes for {} runs", bytes.len(), runs.len());
    }

    /// A cut or flipped stream gives an error or some tiling of the image,
    /// never a panic, a run outside it or an empty run.
    #[test]
    fn damaged_masks_are_rejected_or_tile_the_image() {
        for (w, img) in masks().into_iter().step_by(3) {
            let (_, bytes) = write(&img, w);
            let mut variants: Vec<Vec<u8>> = (0..bytes.len()).map(|i| bytes[..i].to_vec()).collect();
            for i in 0..bytes.len() * 8 {
                let mut b = bytes.clone();
                b[i / 8] ^= 1 << (i % 8);
                variants.push(b);
            }
            for v in variants {
                let mut runs = Vec::new();
                if read_mask(&mut BitReader::new(&v), w, img.len(), &mut runs).is_ok() {
                    assert!(runs.iter().all(|&(s, e)| s < e && e as usize <= img.len()));
                    assert!(runs.windows(2).all(|p| p[0].1 < p[1].0));
                }
            }
        }
    }
}
