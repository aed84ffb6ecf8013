//! Lossless coder of 16-bit images where 0 means "no value".
//!
//! Payload ([`encode_packed`]): `packed:u8 | [value table] | mask_len:u32 | mask |
//! bits_len:u32 | pad:u8 | bits | tables | rans`.
//! - value table (when packed): the sorted distinct values, as varint deltas;
//!   the image is then coded as indices into it (histogram packing).
//! - `mask`: MSB-first bit stream of the hole mask, row by row, each row's
//!   changes between hole and valid coded against the row above's (CCITT
//!   T.6's pass / vertical / horizontal modes; the runs of vertical-0 modes,
//!   the other modes' prefix codes and the horizontal run lengths, adaptive
//!   Golomb-Rice).
//! - `bits`: MSB-first bit stream, after `pad` (< 8) zero bits: per valid pixel
//!   in raster order, the escape code (Exp-Golomb) and low bits of its residual.
//!   The encoder writes it back to front, in its one pass over the symbols.
//! - `tables`: per context, the low-bit shift and the rANS frequencies (varints).
//! - `rans`: four interleaved rANS states (u64 each, 12-bit probabilities,
//!   states in [2^20, 2^52)), then the 32-bit little-endian renormalisation
//!   words, of the residual symbols, each coded with its context's static,
//!   per-frame distribution; symbol `k` (raster order of the valid pixels)
//!   uses state `k mod 4`.
//!
//! Prediction: MED (`median(a, b, a + b − c)`) from the left, up and up-left
//! neighbours when all are valid (no LOCO-I bias correction: it shifts
//! predictions off the discrete depth levels stereo and structured-light
//! cameras produce, which costs far more than it gains); next to holes, the
//! nearest valid neighbour. Context: the bucketed gradient activity of the row
//! above. Encode makes a statistics pass then codes; decode is one pass.
//!
//! Speed: both sides walk the valid runs of each row (no per-pixel hole test),
//! take each row's contexts from the row above in a pass the compiler
//! vectorizes, and keep four rANS states in flight; the decoding table is
//! indexed by context and slot and gives the symbol's frequency, offset and
//! residual in one load (only symbols of contexts with low bits, and escapes,
//! read the bit stream). The hot loops are also
//! compiled for x86-64-v2 (SSE4.2) and v3 (AVX2, BMI2) and picked at run time;
//! there the decoder keeps MED's serial chain in SSE4.1 registers, and on v2
//! the row passes (the encoder's residuals, the decoder's contexts) run in
//! eight 16-bit lanes.
//!
//! Layers, one per submodule: `mask` (the hole mask's valid runs and their
//! row-against-row code), `prediction` (MED, contexts, residual mapping), `rans`
//! (the residual alphabet, frequency tables and the rANS coder's constants),
//! `bits` (bit streams and varints), `pixels` (the decoder's per-pixel loop)
//! and `simd` (the run-time choice of the x86-64-v2/v3 variants). This module
//! holds the frame layout: histogram packing, the encoder's two passes and
//! the decoder's header and tables, with their scratch buffers.

mod bits;
mod mask;
mod pixels;
mod prediction;
mod rans;
mod simd;

use super::CodecError;
use bits::{get_varint, put_varint, BitReader, BitWriter};
use mask::{find_valid_runs, next_run, read_mask, valid_pixels, write_mask};
use pixels::{bit_reads, bits_from, Body, BITS_EVERY, BITS_NONE, BITS_SPARSE};
use prediction::{first_prediction, pack, residual_row, residual_row_u16x8, unpack, unzigzag, zigzag, RowCtx, CONTEXTS, CTX_BITS};
use rans::{
    choose_shift, normalize, EncSym, ESC, EXACT, E_BIAS_SHIFT, E_NEEDS_BITS, E_SYM_SHIFT, HIST, LANES, MAX_HIST_SHIFT, MAX_SHIFT,
    PROB_BITS, PROB_SCALE, RANS_L, RANS_TOP, SYMBOLS,
};
use simd::encode;
pub use simd::CpuLevel;
pub(super) use simd::{cpu_level, LEVEL_CAP};

/// Scratch buffers of the encoder, kept between frames.
#[derive(Default)]
pub(super) struct EncScratch {
    seen: Vec<u8>,
    /// Value → 1 + its position in `levels` (0: a hole).
    map: Vec<u16>,
    /// The frame's distinct valid values, ascending.
    levels: Vec<u16>,
    idx: Vec<u16>,
    runs: Vec<(u32, u32)>,
    mrow: Vec<u32>,
    zero: Vec<u16>,
    ms: Vec<u32>,
    /// Per context and bin (context · HIST + bin), four interleaved counts.
    hist: Vec<[u32; 4]>,
    /// One row's histogram bins.
    brow: Vec<u32>,
    body: Vec<u32>,
    words: Vec<u32>,
    bits: Vec<u8>,
}

/// Scratch buffers of the decoder, kept between frames.
#[derive(Default)]
pub(super) struct DecScratch {
    idx: Vec<u16>,
    table: Vec<u16>,
    runs: Vec<(u32, u32)>,
    row: RowCtx,
    zero: Vec<u16>,
    tab: Vec<u32>,
}
/// Codes `img` with histogram packing when it pays: stereo and structured-light
/// depth (and quantized depth) often uses only a fraction of the values in its
/// range; coding indices into the sorted list of values present, sent up front,
/// shrinks the residuals. Layout: `packed:u8`, then for packed images
/// `count` and the value deltas (varints), then the coded image.
pub(super) fn encode_packed(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
    s.seen.clear();
    s.seen.resize(1 << 16, 0);
    let seen: &mut [u8; 1 << 16] = s.seen.as_mut_slice().try_into().unwrap();
    for &v in img {
        seen[v as usize] = 1;
    }
    seen[0] = 0; // 0 is "no data", never a value
    let (mut index, mut levels) = (std::mem::take(&mut s.map), std::mem::take(&mut s.levels));
    index.resize(1 << 16, 0);
    levels.clear();
    // Only the occupied range is walked (branches there are well predicted).
    let lo = seen.iter().position(|&b| b != 0).unwrap_or(seen.len());
    let hi = seen.iter().rposition(|&b| b != 0).map_or(0, |h| h + 1);
    for v in lo..hi {
        if seen[v] != 0 {
            levels.push(v as u16);
            index[v] = levels.len() as u16;
        }
    }
    index[0] = 0;
    encode_levels(img, &index, &levels, Some(img), w, out, s);
    (s.map, s.levels) = (index, levels);
}

/// Appends the coded image whose pixel `i` is `levels[index[img[i]] − 1]`
/// (0 where `index` gives 0: a hole); `levels` ascending, every one used.
/// With `values: Some(v)`, `v` is that image already (lossless: `img` itself);
/// else it is made when needed. What [`encode_packed`] writes for that image.
pub(super) fn encode_levels(
    img: &[u16],
    index: &[u16],
    levels: &[u16],
    values: Option<&[u16]>,
    w: usize,
    out: &mut Vec<u8>,
    s: &mut EncScratch,
) {
    let index: &[u16; 1 << 16] = index.try_into().expect("a 2^16-entry index");
    let distinct = levels.len() as u32;
    let span = levels.last().map_or(0, |&hi| hi as u32 + 1 - levels[0] as u32);
    let mut idx = std::mem::take(&mut s.idx);
    idx.clear();
    // Pack when at most half the range is used and the table is small next to the image.
    if distinct == 0 || distinct * 2 > span || distinct as usize * 8 > img.len() {
        out.push(0);
        match values {
            Some(v) => encode(v, w, out, s),
            None => {
                idx.extend(img.iter().map(|&v| match index[v as usize] {
                    0 => 0,
                    k => levels[k as usize - 1],
                }));
                encode(&idx, w, out, s);
            }
        }
        s.idx = idx;
        return;
    }
    out.push(1);
    put_varint(out, distinct);
    let mut prev = 0u32;
    for &v in levels {
        put_varint(out, v as u32 - prev);
        prev = v as u32;
    }
    idx.extend(img.iter().map(|&v| index[v as usize]));
    encode(&idx, w, out, s);
    s.idx = idx;
}

/// Decodes what [`encode_packed`] wrote into `out` (`n` pixels of width `w`);
/// valid values are in `1..=max`. `out` is unspecified after an error.
pub(super) fn decode_packed(
    data: &[u8],
    w: usize,
    n: usize,
    max: u32,
    out: &mut Vec<u16>,
    s: &mut DecScratch,
) -> Result<(), CodecError> {
    let (&packed, rest) = data
        .split_first()
        .ok_or(CodecError::Truncated("packing flag"))?;
    if out.len() != n {
        out.clear();
        out.resize(n, 0);
    }
    match packed {
        0 => decode(rest, w, out, max, s),
        1 => {
            let mut pos = 0;
            let count = get_varint(rest, &mut pos)?;
            if count == 0 || count > max {
                return Err(CodecError::Corrupt("value table size out of range"));
            }
            // A full-size table needs no bounds checks (the decoder keeps
            // indices ≤ count, so what is left past it from the last frame
            // is never read; index 0 is a hole).
            let mut table = std::mem::take(&mut s.table);
            table.resize(1 << 16, 0);
            table[0] = 0;
            let mut v = 0u32;
            let mut r = Ok(());
            for t in &mut table[1..=count as usize] {
                let d = match get_varint(rest, &mut pos) {
                    Ok(d) => d,
                    Err(e) => {
                        r = Err(e);
                        break;
                    }
                };
                match v.checked_add(d).filter(|&x| d > 0 && x <= max) {
                    Some(x) => v = x,
                    None => {
                        r = Err(CodecError::Corrupt("value table out of order or range"));
                        break;
                    }
                }
                *t = v as u16;
            }
            let mut idx = std::mem::take(&mut s.idx);
            if r.is_ok() {
                // `decode` writes every pixel: no need to clear the last frame's.
                idx.resize(n, 0);
                r = decode(&rest[pos..], w, &mut idx, count, s);
            }
            if r.is_ok() {
                let table: &[u16; 1 << 16] = table.as_slice().try_into().unwrap();
                for (o, &i) in out.iter_mut().zip(&idx) {
                    *o = table[i as usize];
                }
            }
            s.idx = idx;
            s.table = table;
            r
        }
        _ => Err(CodecError::Corrupt("unknown packing flag")),
    }
}
#[inline(always)]
fn encode_impl<const U16X8: bool>(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
    let n = img.len();
    let h = n / w;
    find_valid_runs(img, &mut s.runs);
    let mut bits = std::mem::take(&mut s.bits);
    bits.clear();
    let mut bw = BitWriter {
        out: bits,
        acc: 0,
        n: 0,
    };
    write_mask(&s.runs, w, n, &mut bw);
    let nvalid = valid_pixels(&s.runs);
    // Pass 1 writes every element: no need to zero what is kept from the last frame.
    s.ms.resize(nvalid, 0);
    // One histogram per packable context, so a context index needs no bounds
    // check; only the CONTEXTS used are cleared and read.
    s.hist.resize(HIST << CTX_BITS, [0; 4]);
    s.hist[..CONTEXTS * HIST].fill([0; 4]);
    s.zero.clear();
    s.zero.resize(w, 0);
    // Pass 1: residuals, contexts and per-context histograms.
    {
        let ms = &mut s.ms[..];
        let hist: &mut [[u32; 4]; HIST << CTX_BITS] = (&mut s.hist[..]).try_into().unwrap();
        let mrow = &mut s.mrow;
        s.brow.resize(w, 0);
        let brow = &mut s.brow[..];
        let (mut k, mut last, mut j) = (0usize, 0i32, 0usize);
        for y in 0..h {
            let cur = &img[y * w..(y + 1) * w];
            let up = if y == 0 { &s.zero[..] } else { &img[(y - 1) * w..y * w] };
            match U16X8 {
                // SAFETY: U16X8 is only set by `encode_v2`, which runs on CPUs with SSE4.1.
                #[cfg(target_arch = "x86_64")]
                true => unsafe { residual_row_u16x8(up, cur, mrow) },
                _ => residual_row(up, cur, mrow),
            }
            let mut from = y * w;
            while let Some((x0, x1)) = next_run(&s.runs, &mut j, &mut from, y * w + w, y * w) {
                let (pred, ctx) = first_prediction(up, x0, last);
                mrow[x0] = pack(zigzag(cur[x0] as i32 - pred), ctx as u32);
                let k1 = k + x1 - x0;
                ms[k..k1].copy_from_slice(&mrow[x0..x1]);
                // Each symbol's histogram bin, in a pass the compiler
                // vectorizes (the octave from the float's exponent) …
                let bins = &mut brow[..x1 - x0];
                for (b, &mc) in bins.iter_mut().zip(&mrow[x0..x1]) {
                    let (m, c) = unpack(mc);
                    let octave = EXACT as u32 - 10 + ((m as f32).to_bits() >> 23) - 127;
                    let bin = if m < EXACT as u32 { m } else { octave.min(HIST as u32 - 1) };
                    *b = c as u32 * HIST as u32 + bin;
                }
                // … then the counts, in four interleaved copies of each bin:
                // runs of equal residuals would otherwise wait on each other's increments.
                let mut quads = bins.chunks_exact(4);
                for q in &mut quads {
                    for (l, &b) in q.iter().enumerate() {
                        hist[b as usize][l] += 1;
                    }
                }
                for (l, &b) in quads.remainder().iter().enumerate() {
                    hist[b as usize][l] += 1;
                }
                k = k1;
                last = cur[x1 - 1] as i32;
            }
        }
    }
    let ms = &s.ms[..];
    let hist: Vec<[u32; HIST]> = s.hist[..CONTEXTS * HIST]
        .chunks_exact(HIST)
        .map(|h| std::array::from_fn(|m| h[m].iter().sum()))
        .collect();
    // Per-context low-bit shift and symbol counts.
    let mut shift = [0u32; 32];
    let mut used = [false; CONTEXTS];
    let mut counts = [[0u32; SYMBOLS]; CONTEXTS];
    for c in 0..CONTEXTS {
        used[c] = hist[c].iter().any(|&k| k > 0);
        if !used[c] {
            continue;
        }
        let sh = choose_shift(&hist[c]);
        shift[c] = sh;
        if sh <= MAX_HIST_SHIFT {
            for (m, &k) in hist[c][..EXACT].iter().enumerate() {
                counts[c][((m as u32) >> sh).min(ESC) as usize] += k;
            }
            counts[c][ESC as usize] += hist[c][EXACT..].iter().sum::<u32>();
        }
    }
    // Larger shifts: the octave bins are too coarse, count from the data.
    if shift.iter().any(|&s| s > MAX_HIST_SHIFT) {
        for &mc in ms {
            let (m, c) = unpack(mc);
            if shift[c] > MAX_HIST_SHIFT {
                counts[c][(m >> shift[c]).min(ESC) as usize] += 1;
            }
        }
    }
    let mut freq = [[0u32; SYMBOLS]; CONTEXTS];
    let mut syms = [EncSym::default(); 32 * SYMBOLS];
    for c in 0..CONTEXTS {
        freq[c] = normalize(&counts[c]);
        let mut acc = 0;
        for s in 0..SYMBOLS {
            syms[c * SYMBOLS + s] = EncSym::new(acc, freq[c][s]);
            acc += freq[c][s];
        }
    }
    let mask = bw.finish();
    out.extend_from_slice(&(mask.len() as u32).to_le_bytes());
    out.extend_from_slice(&mask);
    s.bits = mask;
    // Pass 2, backwards over the symbols (so the decoder reads forwards): rANS,
    // symbol k on state k mod LANES so consecutive symbols' arithmetic overlaps
    // in the CPU, and the escapes and low bits, prepended to the body bit
    // stream (nothing to write when no context shifts and none escapes, the
    // common case for real depth).
    // The symbols that go to the bit stream: every one of a context with low bits, and the escapes.
    let reads: u64 = (0..CONTEXTS)
        .map(|c| if shift[c] > 0 { counts[c].iter().sum::<u32>() } else { counts[c][ESC as usize] } as u64)
        .sum();
    // Output words are stored unconditionally at a cursor that advances only
    // when a word is complete: renormalisation then costs no branch (it is
    // taken every few symbols, unpredictably). The buffers keep their
    // contents between frames (only the cursor's prefix is meaningful), and
    // are sized for the worst case: one rANS word per symbol, one body word
    // for its low bits and two for an escape.
    let escapes: usize = (0..CONTEXTS).map(|c| counts[c][ESC as usize] as usize).sum();
    let (words, body) = (&mut s.words, &mut s.body);
    if words.len() < ms.len() + 1 {
        words.resize(ms.len() + 1, 0);
    }
    if body.len() < ms.len() + 2 * escapes + 1 {
        body.resize(ms.len() + 2 * escapes + 1, 0);
    }
    // Plain slices, so their pointers and lengths stay in registers.
    let (words, body) = (&mut words[..], &mut body[..]);
    let (mut nw, mut nbw) = (0usize, 0usize);
    // The body's first `nb` bits not yet in `body`, in the low bits of `acc`.
    let (mut acc, mut nb) = (0u64, 0u32);
    macro_rules! prepend {
        ($v:expr, $len:expr) => {{
            acc |= ($v as u64) << nb;
            nb += $len;
            body[nbw] = acc as u32;
            let full = nb >= 32;
            nbw += full as usize;
            acc = if full { acc >> 32 } else { acc };
            nb -= 32 * full as u32;
        }};
    }
    let sparse_from = bits_from(&shift);
    macro_rules! code {
        ($mc:expr, $x:expr, $bits:expr) => {{
            let (m, c) = unpack($mc);
            // BITS_SPARSE: only the symbols with low bits or an escape (a
            // rare, well-predicted branch where most contexts have none).
            // The others have shift 0: their symbol is m.
            let q = if $bits == BITS_EVERY || ($bits == BITS_SPARSE && m >= sparse_from[c]) {
                let sh = shift[c];
                let q = m >> sh;
                // Decoding order: escape code, then low bits; prepended in reverse.
                prepend!(m & ((1 << sh) - 1), sh);
                if q >= ESC {
                    let v = q - ESC + 1;
                    let len = 32 - v.leading_zeros();
                    prepend!(v, len);
                    prepend!(0, len - 1);
                }
                q
            } else {
                m
            };
            syms[c * SYMBOLS + q.min(ESC) as usize].put(&mut $x, words, &mut nw);
        }};
    }
    // The last len mod LANES symbols first, then whole groups (symbol k on state k mod LANES).
    let whole = ms.len() - ms.len() % LANES;
    macro_rules! pass2 {
        ($bits:expr) => {{
            let mut x = [RANS_L; LANES];
            for (i, &mc) in ms[whole..].iter().enumerate().rev() {
                code!(mc, x[i % LANES], $bits);
            }
            let [mut x0, mut x1, mut x2, mut x3] = x;
            for mc in ms[..whole].chunks_exact(LANES).rev() {
                code!(mc[3], x3, $bits);
                code!(mc[2], x2, $bits);
                code!(mc[1], x1, $bits);
                code!(mc[0], x0, $bits);
            }
            [x0, x1, x2, x3]
        }};
    }
    let states = match bit_reads(reads, ms.len() as u64, &shift) {
        BITS_NONE => pass2!(BITS_NONE),
        BITS_SPARSE => pass2!(BITS_SPARSE),
        _ => pass2!(BITS_EVERY),
    };
    let (words, body) = (&words[..nw], &body[..nbw]);
    // Body: its length, the zero bits padding its front to whole bytes, then the bits.
    let front = nb.div_ceil(8);
    out.extend_from_slice(&(front + 4 * body.len() as u32).to_le_bytes());
    out.push((8 * front - nb) as u8);
    out.extend_from_slice(&acc.to_be_bytes()[8 - front as usize..]);
    for wd in body.iter().rev() {
        out.extend_from_slice(&wd.to_be_bytes());
    }
    for c in 0..CONTEXTS {
        if !used[c] {
            out.push(0xff);
            continue;
        }
        out.push(shift[c] as u8);
        for &f in &freq[c] {
            put_varint(out, f);
        }
    }
    for st in states {
        out.extend_from_slice(&st.to_le_bytes());
    }
    out.reserve(4 * words.len());
    for wd in words.iter().rev() {
        out.extend_from_slice(&wd.to_le_bytes());
    }
}

/// Decodes `out.len()` pixels of width `w`, every valid value in `1..=max`.
fn decode(
    data: &[u8],
    w: usize,
    out: &mut [u16],
    max: u32,
    s: &mut DecScratch,
) -> Result<(), CodecError> {
    let n = out.len();
    if data.len() < 4 {
        return Err(CodecError::Truncated("lossless header"));
    }
    let mask_len = u32::from_le_bytes(data[..4].try_into().unwrap()) as usize;
    let mask = data
        .get(4..)
        .and_then(|d| d.get(..mask_len))
        .ok_or(CodecError::Truncated("lossless hole mask"))?;
    let mut mr = BitReader::new(mask);
    read_mask(&mut mr, w, n, &mut s.runs)?;
    if mr.pos().div_ceil(8) as usize != mask.len() {
        return Err(CodecError::Corrupt("hole mask longer than its content"));
    }
    let mut pos = 4 + mask_len;
    let head = data
        .get(pos..pos + 5)
        .ok_or(CodecError::Truncated("lossless bit stream header"))?;
    let body_len = u32::from_le_bytes(head[..4].try_into().unwrap()) as usize;
    let pad = head[4] as u32;
    pos += 5;
    let bits = data
        .get(pos..)
        .and_then(|d| d.get(..body_len))
        .ok_or(CodecError::Truncated("lossless bit stream"))?;
    if pad > 7 || (bits.is_empty() && pad > 0) {
        return Err(CodecError::Corrupt("bit stream padding out of range"));
    }
    let mut br = BitReader::new(bits);
    br.skip(pad);
    pos += body_len;
    // Tables.
    let mut shift = [0u32; 32];
    let mut freq = [[0u32; SYMBOLS]; CONTEXTS];
    let mut used = [false; CONTEXTS];
    for c in 0..CONTEXTS {
        let &sh = data
            .get(pos)
            .ok_or(CodecError::Truncated("frequency tables"))?;
        pos += 1;
        if sh == 0xff {
            continue;
        }
        if sh as u32 > MAX_SHIFT {
            return Err(CodecError::Corrupt("low-bit shift out of range"));
        }
        shift[c] = sh as u32;
        used[c] = true;
        let mut acc = 0u32;
        for f in &mut freq[c] {
            *f = get_varint(data, &mut pos)?;
            if *f > PROB_SCALE - acc {
                return Err(CodecError::Corrupt("frequencies exceed the table"));
            }
            acc += *f;
        }
        if acc != PROB_SCALE {
            return Err(CodecError::Corrupt(
                "frequencies do not sum to the table size",
            ));
        }
    }
    let any_bits = (0..CONTEXTS).any(|c| shift[c] > 0 || freq[c][ESC as usize] > 0);
    // Each symbol that goes to the bit stream takes at least one of its bits.
    let reads = if any_bits { (bits.len() as u64 * 8 - pad as u64).max(1) } else { 0 };
    let mode = bit_reads(reads, valid_pixels(&s.runs) as u64, &shift);
    let sparse_from = bits_from(&shift);
    // Decoding tables; an unused context's stays zero (a corrupt stream that
    // reaches it decodes garbage, which the final checks reject).
    s.tab.resize(CONTEXTS << PROB_BITS, 0);
    for c in 0..CONTEXTS {
        let tab = &mut s.tab[c << PROB_BITS..(c + 1) << PROB_BITS];
        if !used[c] {
            tab.fill(0);
            continue;
        }
        let mut acc = 0usize;
        for (sym, &f) in freq[c].iter().enumerate() {
            let field = if mode == BITS_EVERY {
                sym as i32
            } else if sym as u32 >= sparse_from[c] {
                E_NEEDS_BITS + sym as i32
            } else {
                unzigzag(sym as u32)
            };
            let top = (field << E_SYM_SHIFT) as u32;
            for (i, e) in tab[acc..acc + f as usize].iter_mut().enumerate() {
                *e = f | (i as u32) << E_BIAS_SHIFT | top;
            }
            acc += f as usize;
        }
    }
    let rans = &data[pos..];
    if rans.len() < 8 * LANES {
        return Err(CodecError::Truncated("rANS state"));
    }
    let mut x = [0u64; LANES];
    for (l, st) in x.iter_mut().enumerate() {
        *st = u64::from_le_bytes(rans[8 * l..8 * l + 8].try_into().unwrap());
        if !(RANS_L..RANS_TOP).contains(st) {
            return Err(CodecError::Corrupt("rANS state out of range"));
        }
    }
    // Holes are zero; the decoder then writes every valid pixel, so a short
    // gap takes one 16-pixel store (what spills into the next run is written
    // again), not a call to memset: scattered dropouts make many of them.
    let mut end = 0usize;
    for &(a, b) in &s.runs {
        let a = a as usize;
        match out.get_mut(end..end + 16) {
            Some(z) if a - end <= 16 => z.copy_from_slice(&[0; 16]),
            _ => out[end..a].fill(0),
        }
        end = b as usize;
    }
    out[end..].fill(0);
    s.zero.clear();
    s.zero.resize(w, 0);
    let mut d = Body {
        out,
        w,
        runs: &s.runs,
        tab: &s.tab,
        shift: &shift,
        rans,
        rp: 8 * LANES,
        x,
        zero: &s.zero,
        max,
    };
    match mode {
        BITS_NONE => d.run::<BITS_NONE>(&mut br, &mut s.row)?,
        BITS_SPARSE => d.run::<BITS_SPARSE>(&mut br, &mut s.row)?,
        _ => d.run::<BITS_EVERY>(&mut br, &mut s.row)?,
    }
    if br.overrun() {
        return Err(CodecError::Truncated("bit stream ends early"));
    }
    if br.pos() != bits.len() as u64 * 8 {
        return Err(CodecError::Corrupt("bit stream longer than its content"));
    }
    if d.x.iter().any(|&st| st != RANS_L) {
        return Err(CodecError::Corrupt(
            "rANS stream does not end in its initial state",
        ));
    }
    if d.rp != rans.len() {
        return Err(CodecError::Trailing {
            extra: rans.len() - d.rp,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use prediction::HOLE_CTX;
    use crate::camera::DepthImage;
    use crate::depth_codec::{synthetic_frame, DepthDecoder, DepthEncoder};
    use crate::messages::CodecId;

    thread_local! {
        /// Makes this thread's coders touch the bit stream this way (when it has one).
        pub(super) static FORCE_BIT_READS: std::cell::Cell<Option<u8>> = const { std::cell::Cell::new(None) };
        /// The way this thread's coder chose for its last frame.
        pub(super) static CHOSEN_BIT_READS: std::cell::Cell<u8> = const { std::cell::Cell::new(BITS_NONE) };
    }

    /// Both ways of reading the bit stream decode every frame alike, and both
    /// ways of writing it write the same bytes: noisy
    /// frames (low bits in most contexts, which pick BITS_EVERY), and smooth
    /// ones with a few large steps (low bits and escapes only where the
    /// activity is high, which pick BITS_SPARSE).
    #[test]
    fn sparse_and_every_bit_reads_and_writes_code_alike() {
        let mut frames = vec![synthetic_frame(848, 480, 1), synthetic_frame(61, 47, 2)];
        let (w, h) = (160u32, 90u32);
        let steps: Vec<u16> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let step = if x % 37 == 0 || y % 23 == 0 { 9000 + (x * 7919 + y * 104729) % 20000 } else { 0 };
                if (x * 13 + y * 7) % 101 == 0 { 0 } else { (1000 + x / 4 + y / 3 + step) as u16 }
            })
            .collect();
        frames.push(DepthImage { width: w, height: h, depth_unit_m: 0.001, data: steps });
        for (k, img) in frames.iter().enumerate() {
            let mut out = Vec::new();
            DepthEncoder::new().encode(CodecId::DepthLossless, img, &mut out).unwrap();
            let mut chosen = BITS_NONE;
            for forced in [None, Some(BITS_SPARSE), Some(BITS_EVERY)] {
                FORCE_BIT_READS.with(|f| f.set(forced));
                // The encoder's second pass, either way, writes the same bytes.
                let mut again = Vec::new();
                DepthEncoder::new().encode(CodecId::DepthLossless, img, &mut again).unwrap();
                assert!(again == out, "{}x{} written {forced:?}", img.width, img.height);
                let back = DepthDecoder::new().decode(CodecId::DepthLossless, &out, img.width, img.height).unwrap();
                assert!(back == img.data, "{}x{} read {forced:?}", img.width, img.height);
                if forced.is_none() {
                    chosen = CHOSEN_BIT_READS.with(|c| c.get());
                }
            }
            FORCE_BIT_READS.with(|f| f.set(None));
            // The synthetic frames are noisy; the last one has its low bits on its steps only.
            let want = if k == frames.len() - 1 { BITS_SPARSE } else { BITS_EVERY };
            assert_eq!(chosen, want, "{}x{}", img.width, img.height);
        }
    }

    /// A low-activity context with low bits makes every symbol read the bit
    /// stream only where more than one symbol in eight goes to it: a few such
    /// symbols (a sparse context of a quantized frame) keep the branch.
    #[test]
    fn every_symbol_reads_the_bit_stream_only_where_many_go_to_it() {
        let mut shift = [0u32; 32];
        shift[HOLE_CTX / 2 - 1] = 1;
        assert_eq!(bit_reads(0, 1000, &shift), BITS_NONE);
        assert_eq!(bit_reads(125, 1000, &shift), BITS_SPARSE);
        assert_eq!(bit_reads(126, 1000, &shift), BITS_EVERY);
        shift[HOLE_CTX / 2 - 1] = 0;
        shift[HOLE_CTX / 2] = 3;
        assert_eq!(bit_reads(900, 1000, &shift), BITS_SPARSE);
    }

    #[test]
    fn coders_reuse_scratch_across_frame_sizes() {
        let (mut enc, mut dec) = (DepthEncoder::new(), DepthDecoder::new());
        let mut out = Vec::new();
        let mut back = Vec::new();
        for (w, h, seed) in [(848, 480, 1), (64, 48, 2), (320, 240, 3), (848, 480, 4)] {
            let img = synthetic_frame(w, h, seed);
            enc.encode(CodecId::DepthLossless, &img, &mut out).unwrap();
            dec.decode_into(CodecId::DepthLossless, &out, w, h, &mut back).unwrap();
            assert_eq!(back, img.data);
        }
    }
}
