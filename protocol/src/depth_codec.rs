//! Depth and point codecs for the link and recordings (sans-IO).
//!
//! - [`CodecId::Raw16`]: little-endian u16 depth, for reference and debugging.
//! - [`CodecId::DepthLossless`]: a depth-specific lossless coder. The hole
//!   mask (pixels with depth 0) is sent as alternating run lengths; valid
//!   pixels are predicted with JPEG-LS's median-edge detector (MED) from their
//!   valid neighbours, and the residuals are entropy-coded with rANS, one
//!   per-frame distribution per local-activity context (see `mod lossless`).
//! - [`CodecId::DepthSensorPrecision`]: lossy, with a stated bound far below
//!   the D435's own noise: every decoded depth satisfies
//!   `|decoded − original| ≤ max(1 mm, 0.1 % · z² / m)` (see
//!   [`sensor_precision_bound_m`]). Depth is quantized in a companded domain
//!   (the step grows with z², like the sensor's error; levels adapted to the
//!   values present) and goes through the lossless coder, whose histogram
//!   packing codes level indices. Holes stay holes, valid stays valid.
//! - Quantized points ([`encode_points`]/[`decode_points`]) for unorganized
//!   clouds: a grid of `step` metres, deltas between consecutive points,
//!   zig-zag varints, zstd.
//!
//! Every decoder checks its input completely: unknown codec, truncated or
//! over-long payloads, sizes beyond [`MAX_PIXELS`], and garbage give a
//! [`CodecError`], never a panic.

use crate::camera::{DepthImage, Intrinsics, MAX_PIXELS};
use crate::messages::{CloudFrame, CodecId};

/// Errors of the depth and point decoders/encoders.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("unknown codec id {0}")]
    UnknownCodec(u8),
    #[error("codec {0:?} does not encode depth images")]
    NotADepthCodec(CodecId),
    #[error("image size {width}×{height} is zero or exceeds {MAX_PIXELS} pixels")]
    BadSize { width: u64, height: u64 },
    #[error("depth image has {got} values but claims {width}×{height}")]
    SizeMismatch { got: usize, width: u32, height: u32 },
    #[error("payload truncated: {0}")]
    Truncated(&'static str),
    #[error("payload has {extra} trailing bytes after the encoded data")]
    Trailing { extra: usize },
    #[error("corrupt payload: {0}")]
    Corrupt(&'static str),
    #[error("unsupported {what} version {version}")]
    Version { what: &'static str, version: u8 },
    #[error("invalid input: {0}")]
    Invalid(&'static str),
}

impl CodecId {
    /// All codec ids, in wire-id order.
    pub const ALL: [CodecId; 4] = [
        CodecId::Raw16,
        CodecId::DepthLossless,
        CodecId::DepthSensorPrecision,
        CodecId::QuantizedPoints,
    ];

    /// The codec with wire id `id`.
    pub fn from_u8(id: u8) -> Result<CodecId, CodecError> {
        CodecId::ALL
            .get(id as usize)
            .copied()
            .ok_or(CodecError::UnknownCodec(id))
    }

    /// Short name used on command lines and in reports.
    pub fn name(self) -> &'static str {
        match self {
            CodecId::Raw16 => "raw16",
            CodecId::DepthLossless => "lossless",
            CodecId::DepthSensorPrecision => "sensor-precision",
            CodecId::QuantizedPoints => "quantized-points",
        }
    }

    /// The codec called `name` (see [`CodecId::name`]).
    pub fn from_name(name: &str) -> Option<CodecId> {
        CodecId::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Whether decoding gives back exactly what was encoded.
    pub fn is_lossless(self) -> bool {
        matches!(self, CodecId::Raw16 | CodecId::DepthLossless)
    }
}

/// Checks `width × height` is non-zero and within [`MAX_PIXELS`]; returns the pixel count.
pub fn checked_pixels(width: u32, height: u32) -> Result<usize, CodecError> {
    let n = width as u64 * height as u64;
    if n == 0 || n > MAX_PIXELS {
        return Err(CodecError::BadSize {
            width: width as u64,
            height: height as u64,
        });
    }
    Ok(n as usize)
}

/// Encodes `img` with `codec`, replacing the contents of `out`.
pub fn encode(codec: CodecId, img: &DepthImage, out: &mut Vec<u8>) -> Result<(), CodecError> {
    let n = checked_pixels(img.width, img.height)?;
    if img.data.len() != n {
        return Err(CodecError::SizeMismatch {
            got: img.data.len(),
            width: img.width,
            height: img.height,
        });
    }
    out.clear();
    match codec {
        CodecId::Raw16 => {
            out.reserve(2 * n);
            for v in &img.data {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        CodecId::DepthLossless => {
            out.push(LOSSLESS_VERSION);
            lossless::encode_packed(&img.data, img.width as usize, out);
        }
        CodecId::DepthSensorPrecision => {
            if !(img.depth_unit_m.is_finite() && img.depth_unit_m > 0.0) {
                return Err(CodecError::Invalid(
                    "depth unit must be a positive number of metres",
                ));
            }
            let q = quantizer(&img.data, img.depth_unit_m);
            let recon: Vec<u16> = img.data.iter().map(|&v| q[v as usize]).collect();
            out.push(SENSOR_VERSION);
            out.extend_from_slice(&img.depth_unit_m.to_le_bytes());
            // The reconstructed image uses few distinct values: histogram packing in
            // the lossless coder sends them as its value table and codes level indices.
            lossless::encode_packed(&recon, img.width as usize, out);
        }
        CodecId::QuantizedPoints => return Err(CodecError::NotADepthCodec(codec)),
    }
    Ok(())
}

/// Decodes a `width`×`height` depth payload made by [`encode`] with `codec`.
pub fn decode(
    codec: CodecId,
    payload: &[u8],
    width: u32,
    height: u32,
) -> Result<Vec<u16>, CodecError> {
    let n = checked_pixels(width, height)?;
    match codec {
        CodecId::Raw16 => {
            if payload.len() < 2 * n {
                return Err(CodecError::Truncated(
                    "raw16 depth shorter than width × height × 2",
                ));
            }
            if payload.len() > 2 * n {
                return Err(CodecError::Trailing {
                    extra: payload.len() - 2 * n,
                });
            }
            Ok(payload
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect())
        }
        CodecId::DepthLossless => {
            let (&ver, body) = payload
                .split_first()
                .ok_or(CodecError::Truncated("empty lossless payload"))?;
            if ver != LOSSLESS_VERSION {
                return Err(CodecError::Version {
                    what: "lossless depth",
                    version: ver,
                });
            }
            lossless::decode_packed(body, width as usize, n, u16::MAX as u32)
        }
        CodecId::DepthSensorPrecision => {
            let (&ver, body) = payload
                .split_first()
                .ok_or(CodecError::Truncated("empty sensor-precision payload"))?;
            if ver != SENSOR_VERSION {
                return Err(CodecError::Version {
                    what: "sensor-precision depth",
                    version: ver,
                });
            }
            if body.len() < 4 {
                return Err(CodecError::Truncated("sensor-precision header"));
            }
            let unit = f32::from_le_bytes([body[0], body[1], body[2], body[3]]);
            if !(unit.is_finite() && unit > 0.0) {
                return Err(CodecError::Corrupt(
                    "sensor-precision depth unit is not a positive number",
                ));
            }
            lossless::decode_packed(&body[4..], width as usize, n, u16::MAX as u32)
        }
        CodecId::QuantizedPoints => Err(CodecError::NotADepthCodec(codec)),
    }
}

const LOSSLESS_VERSION: u8 = 1;
const SENSOR_VERSION: u8 = 2;
const POINTS_VERSION: u8 = 1;

/// The sensor-precision error bound at depth `z_m` (metres): `max(1 mm, 0.001 · z²)`.
///
/// The D435's RMS depth error is about 2 % of z at 2 m (≈ 0.5 %·z²/m over
/// its range, per Intel's datasheet), so this bound sits well below it.
pub fn sensor_precision_bound_m(z_m: f64) -> f64 {
    (0.001 * z_m * z_m).max(0.001)
}

/// The sensor-precision quantizer for one image: raw depth → reconstructed depth.
///
/// Greedy interval cover of the values present in `data` (smallest first):
/// the lowest uncovered value `x0` gets the level `r`, the largest present
/// value ≤ `x0 + b(x0)`, which then serves every value up to `r + b(x0)`, where
/// `b` is the bound in depth units (rounded down). The bound grows with depth, so
/// every value served is within its own bound; levels are values the camera
/// produced, so depth lattices (stereo disparity steps) survive.
fn quantizer(data: &[u16], unit_m: f32) -> Vec<u16> {
    let unit = unit_m as f64;
    let mut present = vec![false; 65536];
    for &v in data {
        present[v as usize] = true;
    }
    let mut q = vec![0u16; 65536];
    let bound = |x: u32| -> u32 {
        // The tiny slack keeps a bound of exactly n units (1 mm at 1 mm units) from
        // flooring to n − 1 through floating-point error.
        ((sensor_precision_bound_m(x as f64 * unit) / unit + 1e-9).floor()).min(65535.0) as u32
    };
    let mut x = 1u32;
    while x <= u16::MAX as u32 {
        if !present[x as usize] {
            x += 1;
            continue;
        }
        let b = bound(x);
        let top = (x + b).min(u16::MAX as u32);
        let r = (x..=top).rev().find(|&v| present[v as usize]).unwrap_or(x);
        let end = (r + b).min(u16::MAX as u32);
        for v in x..=end {
            q[v as usize] = r as u16;
        }
        x = end + 1;
    }
    q
}

/// Rebuilds the depth image a [`CloudFrame`] carries, checking it against its intrinsics.
///
/// `depth_unit_m` comes from the rover's Hello. The station deprojects the
/// result with [`crate::camera::deproject`] and the frame's intrinsics, which
/// gives the same points the rover built (bit-identical for lossless codecs).
pub fn decode_frame(frame: &CloudFrame, depth_unit_m: f32) -> Result<DepthImage, CodecError> {
    if frame.intrinsics.width != frame.width || frame.intrinsics.height != frame.height {
        return Err(CodecError::Invalid(
            "frame size differs from its intrinsics",
        ));
    }
    if !(depth_unit_m.is_finite() && depth_unit_m > 0.0) {
        return Err(CodecError::Invalid(
            "depth unit must be a positive number of metres",
        ));
    }
    let data = decode(frame.codec, &frame.payload, frame.width, frame.height)?;
    Ok(DepthImage {
        width: frame.width,
        height: frame.height,
        depth_unit_m,
        data,
    })
}

/// Keeps every `n`-th pixel in both directions and scales the intrinsics to
/// match, so the smaller image deprojects to the same rays. `n ≤ 1` copies.
pub fn decimate(img: &DepthImage, intr: &Intrinsics, n: u32) -> (DepthImage, Intrinsics) {
    if n <= 1 {
        return (img.clone(), *intr);
    }
    let (w, h) = (img.width as usize, img.height as usize);
    let n_us = n as usize;
    let (dw, dh) = (w.div_ceil(n_us), h.div_ceil(n_us));
    let mut data = Vec::with_capacity(dw * dh);
    for v in (0..h).step_by(n_us) {
        let row = &img.data[v * w..(v + 1) * w];
        data.extend(row.iter().step_by(n_us));
    }
    let s = 1.0 / n as f32;
    // Pixel u' of the decimated image is pixel n·u' of the original.
    let di = Intrinsics {
        width: dw as u32,
        height: dh as u32,
        fx: intr.fx * s,
        fy: intr.fy * s,
        ppx: intr.ppx * s,
        ppy: intr.ppy * s,
        ..*intr
    };
    (
        DepthImage {
            width: dw as u32,
            height: dh as u32,
            depth_unit_m: img.depth_unit_m,
            data,
        },
        di,
    )
}

/// Lossless coder of 16-bit images where 0 means "no value".
///
/// Payload ([`encode_packed`]): `packed:u8 | [value table] | bits_len:u32 | bits | tables | rans`.
/// - value table (when packed): the sorted distinct values, as varint deltas;
///   the image is then coded as indices into it (histogram packing).
/// - `bits`: MSB-first bit stream: the hole mask as alternating
///   valid/hole run lengths (adaptive Golomb-Rice), then, per valid pixel in
///   raster order, the escape and low bits of its residual.
/// - `tables`: per context, the low-bit shift and the rANS frequencies (varints).
/// - `rans`: byte-wise rANS (10-bit probabilities, two interleaved states) of the residual
///   symbols, each coded with its context's static, per-frame distribution.
///
/// Prediction: MED (`median(a, b, a + b − c)`) from the left, up and up-left
/// neighbours when all are valid (no LOCO-I bias correction: it shifts
/// predictions off the discrete depth levels stereo and structured-light
/// cameras produce, which costs far more than it gains); next to holes, the
/// nearest valid neighbour. Context: the bucketed gradient activity of the row
/// above. Encode makes a statistics pass then codes; decode is one pass.
mod lossless {
    use super::CodecError;

    /// Quotients at or beyond this escape to a raw value (run lengths).
    const LIMIT: u32 = 24;
    /// Bits of an escaped run length (runs are ≤ MAX_PIXELS = 2^24).
    const RUN_RAW_BITS: u32 = 25;
    /// Activity buckets 0..HOLE_CTX, then two "next to a hole" contexts.
    const HOLE_CTX: usize = 16;
    const CONTEXTS: usize = HOLE_CTX + 2;
    /// Residual symbols per context; the last one escapes to an Exp-Golomb value.
    const SYMBOLS: usize = 16;
    const ESC: u32 = SYMBOLS as u32 - 1;
    const PROB_BITS: u32 = 10;
    const PROB_SCALE: u32 = 1 << PROB_BITS;
    /// rANS state lower bound (byte-wise renormalisation keeps x in [L, 256·L)).
    const RANS_L: u32 = 1 << 23;

    /// Running-mean Rice parameter for run lengths.
    struct RunCtx {
        a: u64,
        n: u64,
    }

    impl RunCtx {
        fn k(&self) -> u32 {
            let mut k = 0;
            while (self.n << k) < self.a && k < 24 {
                k += 1;
            }
            k
        }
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

    struct BitWriter {
        out: Vec<u8>,
        acc: u64,
        n: u32,
    }

    impl BitWriter {
        /// Appends the low `len` (≤ 32) bits of `v`, most significant first.
        #[inline(always)]
        fn put(&mut self, v: u32, len: u32) {
            self.acc = (self.acc << len) | v as u64;
            self.n += len;
            while self.n >= 8 {
                self.n -= 8;
                self.out.push((self.acc >> self.n) as u8);
            }
        }
        /// Golomb-Rice code of `m` with parameter `k`, escaping large quotients to `raw` bits.
        fn rice(&mut self, m: u32, k: u32, raw: u32) {
            let q = m >> k;
            if q < LIMIT {
                self.put(1, q + 1);
                if k > 0 {
                    self.put(m & ((1 << k) - 1), k);
                }
            } else {
                self.put(1, LIMIT + 1);
                self.put(m, raw);
            }
        }
        /// Exp-Golomb (order 0) code of `v` (< 2^31).
        #[inline(always)]
        fn exp_golomb(&mut self, v: u32) {
            let n = 32 - (v + 1).leading_zeros();
            self.put(0, n - 1);
            self.put(v + 1, n);
        }
        fn finish(mut self) -> Vec<u8> {
            if self.n > 0 {
                let pad = 8 - self.n;
                self.put(0, pad);
            }
            self.out
        }
    }

    struct BitReader<'a> {
        buf: &'a [u8],
        len_bits: u64,
        pos: u64,
    }

    impl BitReader<'_> {
        #[inline(always)]
        fn window(&self) -> u64 {
            let byte = (self.pos >> 3) as usize;
            let w = if byte + 8 <= self.buf.len() {
                u64::from_be_bytes(self.buf[byte..byte + 8].try_into().unwrap())
            } else {
                // Near (or, for garbage, past) the end: zero-fill; `overrun` reports it.
                let mut t = [0u8; 8];
                let tail = self.buf.get(byte..).unwrap_or(&[]);
                t[..tail.len()].copy_from_slice(tail);
                u64::from_be_bytes(t)
            };
            w << (self.pos & 7)
        }
        #[inline(always)]
        fn get(&mut self, len: u32) -> u32 {
            if len == 0 {
                return 0;
            }
            let v = (self.window() >> (64 - len)) as u32;
            self.pos += len as u64;
            v
        }
        fn rice(&mut self, k: u32, raw: u32) -> u32 {
            let lz = self.window().leading_zeros();
            if lz < LIMIT {
                self.pos += lz as u64 + 1;
                (lz << k) | self.get(k)
            } else {
                self.pos += LIMIT as u64 + 1;
                self.get(raw)
            }
        }
        #[inline(always)]
        fn exp_golomb(&mut self) -> Result<u32, CodecError> {
            let lz = self.window().leading_zeros();
            if lz > 20 {
                return Err(CodecError::Corrupt("escape code too long"));
            }
            self.pos += lz as u64;
            Ok(self.get(lz + 1) - 1)
        }
        fn overrun(&self) -> bool {
            self.pos > self.len_bits
        }
    }

    #[inline(always)]
    fn bucket(act: u32) -> usize {
        // 0, 1, 2, 3, then half-octaves: 4-5, 6-7, 8-11, 12-15, ..., capped.
        if act < 4 {
            return act as usize;
        }
        let l = 31 - act.leading_zeros();
        ((2 * l + ((act >> (l - 1)) & 1)) as usize).min(HOLE_CTX - 1)
    }

    /// Prediction and context of the valid pixel at `i` from already coded pixels.
    ///
    /// The context only looks at the row above, so the decoder knows it before
    /// the left neighbour is reconstructed (that keeps the serial dependency
    /// chain per pixel short).
    #[inline(always)]
    fn predict(img: &[u16], i: usize, x: usize, y: usize, w: usize, last: i32) -> (i32, usize) {
        let a = if x > 0 { img[i - 1] as i32 } else { 0 };
        let (b, c, d) = if y > 0 {
            let up = i - w;
            (
                img[up] as i32,
                if x > 0 { img[up - 1] as i32 } else { 0 },
                if x + 1 < w { img[up + 1] as i32 } else { 0 },
            )
        } else {
            (0, 0, 0)
        };
        if a != 0 && b != 0 && c != 0 {
            // MED is the median of a, b and a + b − c.
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            let pred = (a + b - c).max(lo).min(hi);
            let d = if d != 0 { d } else { b };
            let act = (d - b).unsigned_abs() + 2 * (b - c).unsigned_abs();
            (pred, bucket(act))
        } else {
            let pred = if a != 0 {
                a
            } else if b != 0 {
                b
            } else if c != 0 {
                c
            } else if d != 0 {
                d
            } else {
                last
            };
            (pred, HOLE_CTX + (a == 0 && b == 0) as usize)
        }
    }

    #[inline(always)]
    fn zigzag(e: i32) -> u32 {
        ((e << 1) ^ (e >> 31)) as u32
    }

    #[inline(always)]
    fn unzigzag(m: u32) -> i32 {
        ((m >> 1) as i32) ^ -((m & 1) as i32)
    }

    fn put_varint(out: &mut Vec<u8>, mut v: u32) {
        while v >= 0x80 {
            out.push(v as u8 | 0x80);
            v >>= 7;
        }
        out.push(v as u8);
    }

    fn get_varint(data: &[u8], pos: &mut usize) -> Result<u32, CodecError> {
        let mut v = 0u32;
        for shift in (0..35).step_by(7) {
            let &b = data
                .get(*pos)
                .ok_or(CodecError::Truncated("frequency tables"))?;
            *pos += 1;
            v |= ((b & 0x7f) as u32).checked_shl(shift).unwrap_or(0);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(CodecError::Corrupt("varint too long"))
    }

    /// Scales `counts` to frequencies summing to PROB_SCALE, every seen symbol ≥ 1.
    fn normalize(counts: &[u32; SYMBOLS]) -> [u32; SYMBOLS] {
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

    /// Histogram bins of mapped residuals used to choose the low-bit shift.
    const HIST: usize = 1024;

    /// Estimated bits of one context's residuals at low-bit shift `s`.
    fn shift_cost(hist: &[u32; HIST], s: u32) -> f64 {
        let mut sc = [0u32; SYMBOLS];
        let mut extra = 0f64;
        for (m, &k) in hist.iter().enumerate() {
            if k == 0 {
                continue;
            }
            let q = (m as u32) >> s;
            if q >= ESC {
                let v = q - ESC + 1;
                extra += k as f64 * (2 * (31 - v.leading_zeros()) + 1) as f64;
            }
            sc[q.min(ESC) as usize] += k;
        }
        let n: u32 = sc.iter().sum();
        let ent: f64 = sc
            .iter()
            .filter(|&&k| k > 0)
            .map(|&k| k as f64 * (n as f64 / k as f64).log2())
            .sum();
        ent + extra + n as f64 * s as f64
    }

    /// A symbol's rANS encoding constants (ryg_rans's reciprocal form, valid for x < 2^31).
    #[derive(Clone, Copy, Default)]
    struct EncSym {
        x_max: u32,
        rcp: u32,
        rcp_shift: u32,
        bias: u32,
        cmpl: u32,
    }

    impl EncSym {
        fn new(start: u32, freq: u32) -> EncSym {
            if freq == 0 {
                return EncSym::default();
            }
            let x_max = ((RANS_L >> PROB_BITS) << 8) * freq;
            let cmpl = PROB_SCALE - freq;
            if freq == 1 {
                return EncSym {
                    x_max,
                    rcp: u32::MAX,
                    rcp_shift: 0,
                    bias: start + PROB_SCALE - 1,
                    cmpl,
                };
            }
            let mut shift = 0;
            while freq > (1u32 << shift) {
                shift += 1;
            }
            let rcp = (1u64 << (shift + 31)).div_ceil(freq as u64) as u32;
            EncSym {
                x_max,
                rcp,
                rcp_shift: shift - 1,
                bias: start,
                cmpl,
            }
        }
    }

    /// Codes `img` with histogram packing when it pays: stereo and structured-light
    /// depth (and quantized depth) often uses only a fraction of the values in its
    /// range; coding indices into the sorted list of values present, sent up front,
    /// shrinks the residuals. Layout: `packed:u8`, then for packed images
    /// `count` and the value deltas (varints), then the coded image.
    pub(super) fn encode_packed(img: &[u16], w: usize, out: &mut Vec<u8>) {
        let mut present = vec![0u64; 1024];
        for &v in img {
            present[v as usize >> 6] |= 1 << (v & 63);
        }
        present[0] &= !1; // 0 is "no data", never a value
        let distinct: u32 = present.iter().map(|b| b.count_ones()).sum();
        let lo = present
            .iter()
            .position(|&b| b != 0)
            .map(|i| i * 64 + present[i].trailing_zeros() as usize);
        let hi = present
            .iter()
            .rposition(|&b| b != 0)
            .map(|i| i * 64 + 63 - present[i].leading_zeros() as usize);
        let span = match (lo, hi) {
            (Some(lo), Some(hi)) => (hi - lo + 1) as u32,
            _ => 0,
        };
        // Pack when at most half the range is used and the table is small next to the image.
        if distinct == 0 || distinct * 2 > span || distinct as usize * 8 > img.len() {
            out.push(0);
            encode(img, w, out);
            return;
        }
        out.push(1);
        put_varint(out, distinct);
        let mut map = vec![0u16; 65536];
        let (mut prev, mut k) = (0u32, 0u16);
        for v in 1..65536u32 {
            if present[v as usize >> 6] >> (v & 63) & 1 == 1 {
                put_varint(out, v - prev);
                prev = v;
                k += 1;
                map[v as usize] = k;
            }
        }
        let idx: Vec<u16> = img.iter().map(|&v| map[v as usize]).collect();
        encode(&idx, w, out);
    }

    /// Decodes what [`encode_packed`] wrote; valid values are in `1..=max`.
    pub(super) fn decode_packed(
        data: &[u8],
        w: usize,
        n: usize,
        max: u32,
    ) -> Result<Vec<u16>, CodecError> {
        let (&packed, rest) = data
            .split_first()
            .ok_or(CodecError::Truncated("packing flag"))?;
        match packed {
            0 => decode(rest, w, n, max),
            1 => {
                let mut pos = 0;
                let count = get_varint(rest, &mut pos)?;
                if count == 0 || count > max {
                    return Err(CodecError::Corrupt("value table size out of range"));
                }
                let mut table = Vec::with_capacity(count as usize + 1);
                table.push(0u16);
                let mut v = 0u32;
                for _ in 0..count {
                    let d = get_varint(rest, &mut pos)?;
                    v = v
                        .checked_add(d)
                        .filter(|&x| d > 0 && x <= max)
                        .ok_or(CodecError::Corrupt("value table out of order or range"))?;
                    table.push(v as u16);
                }
                let mut img = decode(&rest[pos..], w, n, count)?;
                for p in img.iter_mut() {
                    *p = table[*p as usize];
                }
                Ok(img)
            }
            _ => Err(CodecError::Corrupt("unknown packing flag")),
        }
    }

    /// Appends the coded image to `out`.
    pub(super) fn encode(img: &[u16], w: usize, out: &mut Vec<u8>) {
        let mut bw = BitWriter {
            out: Vec::with_capacity(img.len() / 16),
            acc: 0,
            n: 0,
        };
        // Hole mask as alternating runs, starting with a (possibly empty) valid run.
        let mut runs = run_ctxs();
        let (mut i, mut kind) = (0usize, 0usize);
        while i < img.len() {
            let start = i;
            if kind == 0 {
                while i < img.len() && img[i] != 0 {
                    i += 1;
                }
            } else {
                while i < img.len() && img[i] == 0 {
                    i += 1;
                }
            }
            let r = (i - start) as u32;
            bw.rice(r, runs[kind].k(), RUN_RAW_BITS);
            runs[kind].update(r);
            kind ^= 1;
        }
        // Pass 1: residuals, contexts and per-context histograms.
        let mut ms: Vec<u32> = Vec::with_capacity(img.len());
        let mut cs: Vec<u8> = Vec::with_capacity(img.len());
        let mut hist = vec![[0u32; HIST]; CONTEXTS];
        let mut sum_m = [0u64; CONTEXTS];
        let mut cnt = [0u64; CONTEXTS];
        let mut last = 0i32;
        let h = img.len() / w;
        for y in 0..h {
            let row = y * w;
            for x in 0..w {
                let i = row + x;
                let v = img[i] as i32;
                if v == 0 {
                    continue;
                }
                let (pred, ci) = predict(img, i, x, y, w, last);
                let m = zigzag(v - pred);
                ms.push(m);
                cs.push(ci as u8);
                hist[ci][(m as usize).min(HIST - 1)] += 1;
                sum_m[ci] += m as u64;
                cnt[ci] += 1;
                last = v;
            }
        }
        // Per-context low-bit shift: the cheapest of a few candidates around the
        // one that brings the mean residual under 4, costed from the histogram.
        let mut shift = [0u32; CONTEXTS];
        for c in 0..CONTEXTS {
            if cnt[c] == 0 {
                continue;
            }
            let mean = sum_m[c] / cnt[c];
            let mut s0 = 0u32;
            while (mean >> s0) > 3 && s0 < 16 {
                s0 += 1;
            }
            let mut best = (f64::INFINITY, 0u32);
            for s in s0.saturating_sub(2)..=s0 {
                let cost = shift_cost(&hist[c], s);
                if cost < best.0 {
                    best = (cost, s);
                }
            }
            shift[c] = best.1;
        }
        // Symbol counts. The histogram's last bin holds every m ≥ HIST − 1, which is
        // an escape for shifts ≤ MAX_HIST_SHIFT; larger shifts need a pass over the data.
        const MAX_HIST_SHIFT: u32 = (HIST as u32 - 1).ilog2() - ESC.ilog2() - 1;
        let mut counts = [[0u32; SYMBOLS]; CONTEXTS];
        for c in 0..CONTEXTS {
            if shift[c] <= MAX_HIST_SHIFT {
                for (m, &k) in hist[c].iter().enumerate() {
                    counts[c][((m as u32) >> shift[c]).min(ESC) as usize] += k;
                }
            }
        }
        if shift.iter().any(|&s| s > MAX_HIST_SHIFT) {
            for (&m, &c) in ms.iter().zip(&cs) {
                let c = c as usize;
                if shift[c] > MAX_HIST_SHIFT {
                    counts[c][(m >> shift[c]).min(ESC) as usize] += 1;
                }
            }
        }
        let mut freq = [[0u32; SYMBOLS]; CONTEXTS];
        let mut start = [[0u32; SYMBOLS]; CONTEXTS];
        for c in 0..CONTEXTS {
            freq[c] = normalize(&counts[c]);
            let mut acc = 0;
            for s in 0..SYMBOLS {
                start[c][s] = acc;
                acc += freq[c][s];
            }
        }
        // Pass 2: escapes and low bits, in decoding order (nothing to write when
        // no context shifts and none escapes, the common case for real depth).
        let any_bits = (0..CONTEXTS).any(|c| shift[c] > 0 || counts[c][ESC as usize] > 0);
        for (&m, &c) in ms.iter().zip(&cs).filter(|_| any_bits) {
            let sh = shift[c as usize];
            let q = m >> sh;
            if q >= ESC {
                bw.exp_golomb(q - ESC);
            }
            if sh > 0 {
                bw.put(m & ((1 << sh) - 1), sh);
            }
        }
        let bits = bw.finish();
        out.extend_from_slice(&(bits.len() as u32).to_le_bytes());
        out.extend_from_slice(&bits);
        for c in 0..CONTEXTS {
            if cnt[c] == 0 {
                out.push(0xff);
                continue;
            }
            out.push(shift[c] as u8);
            for &f in &freq[c] {
                put_varint(out, f);
            }
        }
        // Pass 3: rANS, backwards, so the decoder reads forwards. Two states take
        // alternate symbols, so consecutive symbols' arithmetic overlaps in the CPU.
        let mut rans: Vec<u8> = Vec::with_capacity(ms.len() / 4 + 8);
        let mut syms = [[EncSym::default(); SYMBOLS]; CONTEXTS];
        for c in 0..CONTEXTS {
            for s in 0..SYMBOLS {
                syms[c][s] = EncSym::new(start[c][s], freq[c][s]);
            }
        }
        // `x` codes the current symbol, `y` the next; swapping them per symbol keeps both
        // states in registers (an array indexed by parity would go through memory).
        let (mut x, mut y) = (RANS_L, RANS_L);
        for (&m, &c) in ms.iter().zip(&cs).rev() {
            let c = c as usize;
            let sym = &syms[c][(m >> shift[c]).min(ESC) as usize];
            while x >= sym.x_max {
                rans.push(x as u8);
                x >>= 8;
            }
            // x' = (x / f) · 2^PROB_BITS + x mod f + start, with the division by a reciprocal.
            let q = (((x as u64 * sym.rcp as u64) >> 32) as u32) >> sym.rcp_shift;
            x = x
                .wrapping_add(sym.bias)
                .wrapping_add(q.wrapping_mul(sym.cmpl));
            std::mem::swap(&mut x, &mut y);
        }
        // After the last swap, `y` holds the state of symbol 0 (even symbols), `x` the odd one.
        rans.extend_from_slice(&x.to_be_bytes());
        rans.extend_from_slice(&y.to_be_bytes());
        rans.reverse();
        out.extend_from_slice(&rans);
    }

    /// Decodes `n` pixels of width `w`, every valid value in `1..=max`.
    pub(super) fn decode(
        data: &[u8],
        w: usize,
        n: usize,
        max: u32,
    ) -> Result<Vec<u16>, CodecError> {
        if data.len() < 4 {
            return Err(CodecError::Truncated("lossless header"));
        }
        let bits_len = u32::from_le_bytes(data[..4].try_into().unwrap()) as usize;
        let bits = data
            .get(4..4 + bits_len)
            .ok_or(CodecError::Truncated("lossless bit stream"))?;
        let mut br = BitReader {
            buf: bits,
            len_bits: bits.len() as u64 * 8,
            pos: 0,
        };
        let mut img = vec![0u16; n];
        let mut runs = run_ctxs();
        let (mut i, mut kind) = (0usize, 0usize);
        while i < n {
            let r = br.rice(runs[kind].k(), RUN_RAW_BITS) as usize;
            runs[kind].update(r as u32);
            if r > n - i {
                return Err(CodecError::Corrupt("hole-mask runs exceed the image"));
            }
            if kind == 0 {
                // Placeholder: non-zero marks "valid, value still to decode".
                img[i..i + r].fill(1);
            }
            i += r;
            kind ^= 1;
            if br.overrun() {
                return Err(CodecError::Truncated("hole mask ends early"));
            }
        }
        // Tables.
        let mut pos = 4 + bits_len;
        let mut shift = [0u32; CONTEXTS];
        let mut used = [false; CONTEXTS];
        let mut freq = [[0u32; SYMBOLS]; CONTEXTS];
        let mut start = [[0u32; SYMBOLS]; CONTEXTS];
        let mut lut = vec![0u8; CONTEXTS * PROB_SCALE as usize];
        for c in 0..CONTEXTS {
            let &sh = data
                .get(pos)
                .ok_or(CodecError::Truncated("frequency tables"))?;
            pos += 1;
            if sh == 0xff {
                continue;
            }
            if sh > 16 {
                return Err(CodecError::Corrupt("low-bit shift out of range"));
            }
            shift[c] = sh as u32;
            used[c] = true;
            let mut acc = 0u32;
            for s in 0..SYMBOLS {
                let f = get_varint(data, &mut pos)?;
                if f > PROB_SCALE - acc {
                    return Err(CodecError::Corrupt("frequencies exceed the table"));
                }
                freq[c][s] = f;
                start[c][s] = acc;
                lut[c * PROB_SCALE as usize + acc as usize..][..f as usize].fill(s as u8);
                acc += f;
            }
            if acc != PROB_SCALE {
                return Err(CodecError::Corrupt(
                    "frequencies do not sum to the table size",
                ));
            }
        }
        let rans = &data[pos..];
        if rans.len() < 8 {
            return Err(CodecError::Truncated("rANS state"));
        }
        // `sa` decodes the current symbol, `sb` the next (see the encoder).
        let mut sa = u32::from_le_bytes(rans[..4].try_into().unwrap());
        let mut sb = u32::from_le_bytes(rans[4..8].try_into().unwrap());
        let mut rp = 8usize;
        let mut last = 0i32;
        let h = n / w;
        let mask = PROB_SCALE - 1;
        for y in 0..h {
            let row = y * w;
            for xx in 0..w {
                let i = row + xx;
                if img[i] == 0 {
                    continue;
                }
                let (pred, ci) = predict(&img, i, xx, y, w, last);
                if !used[ci] {
                    return Err(CodecError::Corrupt("pixel in a context with no table"));
                }
                let slot = sa & mask;
                let s = lut[ci * PROB_SCALE as usize + slot as usize] as usize;
                sa = freq[ci][s] * (sa >> PROB_BITS) + slot - start[ci][s];
                while sa < RANS_L {
                    let &b = rans
                        .get(rp)
                        .ok_or(CodecError::Truncated("rANS stream ends early"))?;
                    rp += 1;
                    sa = (sa << 8) | b as u32;
                }
                std::mem::swap(&mut sa, &mut sb);
                let sh = shift[ci];
                let mut q = s as u32;
                if q == ESC {
                    q += br.exp_golomb()?;
                }
                let m = (q << sh) | br.get(sh);
                if m > 1 << 17 {
                    return Err(CodecError::Corrupt("residual out of range"));
                }
                let e = unzigzag(m);
                let v = pred + e;
                if v < 1 || v as u32 > max {
                    return Err(CodecError::Corrupt("decoded depth out of range"));
                }
                img[i] = v as u16;
                last = v;
            }
            if br.overrun() {
                return Err(CodecError::Truncated("bit stream ends early"));
            }
        }
        if br.overrun() {
            return Err(CodecError::Truncated("bit stream ends early"));
        }
        if br.pos.div_ceil(8) as usize != bits.len() {
            return Err(CodecError::Corrupt("bit stream longer than its content"));
        }
        if sa != RANS_L || sb != RANS_L {
            return Err(CodecError::Corrupt(
                "rANS stream does not end in its initial state",
            ));
        }
        if rp != rans.len() {
            return Err(CodecError::Trailing {
                extra: rans.len() - rp,
            });
        }
        Ok(img)
    }
}

/// Encodes unorganized points on a grid of `step_m` metres (error ≤ step/2
/// per coordinate), replacing the contents of `out`.
///
/// Order is kept. Layout: version, step (f32), count (u32), then zstd of the
/// zig-zag varint deltas between consecutive grid points.
pub fn encode_points(
    points: &[[f32; 3]],
    step_m: f32,
    out: &mut Vec<u8>,
) -> Result<(), CodecError> {
    if !(step_m.is_finite() && step_m > 0.0) {
        return Err(CodecError::Invalid(
            "point grid step must be a positive number of metres",
        ));
    }
    if points.len() as u64 > MAX_PIXELS {
        return Err(CodecError::Invalid("too many points"));
    }
    let inv = 1.0 / step_m as f64;
    let mut raw = Vec::with_capacity(points.len() * 4);
    let mut prev = [0i64; 3];
    for p in points {
        for (k, &c) in p.iter().enumerate() {
            let q = (c as f64 * inv).round();
            if !q.is_finite() || q.abs() > i32::MAX as f64 {
                return Err(CodecError::Invalid(
                    "point coordinate is not finite or too far for the grid",
                ));
            }
            let q = q as i64;
            let d = q - prev[k];
            prev[k] = q;
            let mut z = ((d << 1) ^ (d >> 63)) as u64;
            while z >= 0x80 {
                raw.push((z as u8) | 0x80);
                z >>= 7;
            }
            raw.push(z as u8);
        }
    }
    out.clear();
    out.push(POINTS_VERSION);
    out.extend_from_slice(&step_m.to_le_bytes());
    out.extend_from_slice(&(points.len() as u32).to_le_bytes());
    let packed = zstd::bulk::compress(&raw, 3).map_err(|_| CodecError::Invalid("zstd failed"))?;
    out.extend_from_slice(&packed);
    Ok(())
}

/// Decodes points made by [`encode_points`].
pub fn decode_points(payload: &[u8]) -> Result<Vec<[f32; 3]>, CodecError> {
    if payload.len() < 9 {
        return Err(CodecError::Truncated("quantized-points header"));
    }
    if payload[0] != POINTS_VERSION {
        return Err(CodecError::Version {
            what: "quantized points",
            version: payload[0],
        });
    }
    let step = f32::from_le_bytes(payload[1..5].try_into().unwrap());
    let count = u32::from_le_bytes(payload[5..9].try_into().unwrap()) as u64;
    if !(step.is_finite() && step > 0.0) {
        return Err(CodecError::Corrupt(
            "quantized-points step is not a positive number",
        ));
    }
    if count > MAX_PIXELS {
        return Err(CodecError::Corrupt(
            "quantized-points count exceeds the limit",
        ));
    }
    // Each coordinate delta is at most 5 varint bytes (|delta| < 2^32).
    let cap = (count as usize * 15).max(1);
    let raw = zstd::bulk::decompress(&payload[9..], cap)
        .map_err(|_| CodecError::Corrupt("quantized-points zstd stream"))?;
    let mut pts = Vec::with_capacity(count as usize);
    let mut prev = [0i64; 3];
    let mut pos = 0usize;
    for _ in 0..count {
        let mut p = [0f32; 3];
        for k in 0..3 {
            let mut z: u64 = 0;
            let mut shift = 0;
            loop {
                let &b = raw
                    .get(pos)
                    .ok_or(CodecError::Truncated("quantized-points data"))?;
                pos += 1;
                z |= ((b & 0x7f) as u64) << shift;
                if b & 0x80 == 0 {
                    break;
                }
                shift += 7;
                if shift > 35 {
                    return Err(CodecError::Corrupt("quantized-points varint too long"));
                }
            }
            let d = ((z >> 1) as i64) ^ -((z & 1) as i64);
            let q = prev[k]
                .checked_add(d)
                .ok_or(CodecError::Corrupt("quantized-points delta overflow"))?;
            if q.abs() > i32::MAX as i64 {
                return Err(CodecError::Corrupt(
                    "quantized-points coordinate out of range",
                ));
            }
            prev[k] = q;
            p[k] = (q as f64 * step as f64) as f32;
        }
        pts.push(p);
    }
    if pos != raw.len() {
        return Err(CodecError::Trailing {
            extra: raw.len() - pos,
        });
    }
    Ok(pts)
}

/// A deterministic D435-like depth frame for tests and benchmarks: a ground
/// plane seen from 0.25 m up and tilted 10° down, a few boxes, noise with
/// σ = 0.2 %·z²/m ... (stereo-like, growing with z²) and ~3 % holes.
pub fn synthetic_frame(width: u32, height: u32, seed: u64) -> DepthImage {
    // Small xorshift generator: the protocol crate has no runtime RNG dependency.
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let intr = Intrinsics::from_fov(width, height, 87f32.to_radians(), 58f32.to_radians());
    let (cam_h, pitch) = (0.25f64, 10f64.to_radians());
    let boxes = [
        (-0.6f64, 0.4f64, 1.5f64, 0.5f64),
        (0.8, 0.3, 2.5, 0.4),
        (-0.2, 0.6, 4.0, 0.7),
    ];
    let mut data = Vec::with_capacity((width * height) as usize);
    for v in 0..height {
        for u in 0..width {
            let xn = (u as f64 - intr.ppx as f64) / intr.fx as f64;
            let yn = (v as f64 - intr.ppy as f64) / intr.fy as f64;
            // Ray in a level frame: forward f, down dn.
            let (sp, cp) = pitch.sin_cos();
            let f = cp - yn * sp;
            let dn = sp + yn * cp;
            let mut z = f64::INFINITY;
            if dn > 1e-6 {
                let t = cam_h / dn; // ray parameter where it hits the ground
                z = t; // optical z of a ray (xn, yn, 1) is the parameter itself
            }
            for &(bx, bw, bz, bh) in &boxes {
                // Vertical front face at forward distance bz, lateral [bx, bx+bw], height [0, bh].
                if f > 1e-6 {
                    let t = bz / f;
                    let lat = xn * t;
                    let up = cam_h - dn * t;
                    if lat >= bx && lat <= bx + bw && up >= 0.0 && up <= bh && t < z {
                        z = t;
                    }
                }
            }
            let d = if !z.is_finite() || z > 8.0 || rnd() < 0.03 {
                0
            } else {
                // Box-Muller normal noise, σ = 0.002·z² m.
                let g =
                    (-2.0 * rnd().max(1e-12).ln()).sqrt() * (std::f64::consts::TAU * rnd()).cos();
                let zn = z + g * 0.002 * z * z;
                (zn * 1000.0).round().clamp(0.0, 65535.0) as u16
            };
            data.push(d);
        }
    }
    DepthImage {
        width,
        height,
        depth_unit_m: 0.001,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, RngCore, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn frames() -> Vec<DepthImage> {
        let mut v = vec![synthetic_frame(848, 480, 1), synthetic_frame(64, 48, 2)];
        // Edge cases: all holes, no holes, single row/column, extreme values.
        v.push(DepthImage {
            width: 17,
            height: 3,
            depth_unit_m: 0.001,
            data: vec![0; 51],
        });
        v.push(DepthImage {
            width: 5,
            height: 4,
            depth_unit_m: 0.001,
            data: (1..=20).map(|i| i * 3000).collect(),
        });
        v.push(DepthImage {
            width: 1,
            height: 9,
            depth_unit_m: 0.001,
            data: vec![65535, 1, 65535, 0, 1, 2, 0, 0, 40000],
        });
        v.push(DepthImage {
            width: 9,
            height: 1,
            depth_unit_m: 0.001,
            data: vec![1, 65535, 1, 0, 0, 2, 3, 0, 7],
        });
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let data = (0..40 * 30)
            .map(|_| {
                if rng.gen_bool(0.3) {
                    0
                } else {
                    rng.gen::<u16>()
                }
            })
            .collect();
        v.push(DepthImage {
            width: 40,
            height: 30,
            depth_unit_m: 0.001,
            data,
        });
        v
    }

    #[test]
    fn lossless_codecs_round_trip_exactly() {
        for img in frames() {
            for codec in [CodecId::Raw16, CodecId::DepthLossless] {
                let mut out = Vec::new();
                encode(codec, &img, &mut out).unwrap();
                let back = decode(codec, &out, img.width, img.height).unwrap();
                assert_eq!(back, img.data, "{codec:?} {}x{}", img.width, img.height);
            }
        }
    }

    #[test]
    fn lossless_beats_raw_on_a_d435_like_frame() {
        let img = synthetic_frame(848, 480, 3);
        let mut out = Vec::new();
        encode(CodecId::DepthLossless, &img, &mut out).unwrap();
        let zstd3 = zstd::bulk::compress(&encode_raw(&img), 3).unwrap();
        assert!(
            out.len() < zstd3.len(),
            "lossless {} B vs zstd-3 {} B",
            out.len(),
            zstd3.len()
        );
    }

    fn encode_raw(img: &DepthImage) -> Vec<u8> {
        let mut out = Vec::new();
        encode(CodecId::Raw16, img, &mut out).unwrap();
        out
    }

    #[test]
    fn sensor_precision_meets_its_bound_on_every_pixel() {
        for unit in [0.001f32, 0.0001, 0.00025, 0.01] {
            for mut img in frames() {
                img.depth_unit_m = unit;
                let mut out = Vec::new();
                encode(CodecId::DepthSensorPrecision, &img, &mut out).unwrap();
                let back =
                    decode(CodecId::DepthSensorPrecision, &out, img.width, img.height).unwrap();
                for (&o, &d) in img.data.iter().zip(&back) {
                    assert_eq!(o == 0, d == 0, "holes stay holes, valid stays valid");
                    let z = o as f64 * unit as f64;
                    let err = (d as f64 - o as f64).abs() * unit as f64;
                    assert!(
                        err <= sensor_precision_bound_m(z) + 1e-9,
                        "unit {unit}: {o} -> {d}"
                    );
                }
            }
        }
    }

    #[test]
    fn sensor_precision_is_smaller_than_lossless() {
        let img = synthetic_frame(848, 480, 4);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        encode(CodecId::DepthLossless, &img, &mut a).unwrap();
        encode(CodecId::DepthSensorPrecision, &img, &mut b).unwrap();
        assert!(
            b.len() * 10 < a.len() * 8,
            "sensor {} vs lossless {}",
            b.len(),
            a.len()
        );
    }

    #[test]
    fn bad_sizes_and_ids_are_errors() {
        assert_eq!(CodecId::from_u8(9), Err(CodecError::UnknownCodec(9)));
        for (w, h) in [(0, 10), (10, 0), (u32::MAX, u32::MAX), (1 << 16, 1 << 16)] {
            for codec in CodecId::ALL {
                assert!(
                    matches!(
                        decode(codec, &[1, 2, 3], w, h),
                        Err(CodecError::BadSize { .. })
                    ),
                    "{w}x{h}"
                );
            }
        }
        let img = DepthImage {
            width: 4,
            height: 4,
            depth_unit_m: 0.001,
            data: vec![1; 15],
        };
        assert!(matches!(
            encode(CodecId::DepthLossless, &img, &mut Vec::new()),
            Err(CodecError::SizeMismatch { .. })
        ));
        let img = DepthImage {
            width: 4,
            height: 4,
            depth_unit_m: 0.001,
            data: vec![1; 16],
        };
        assert_eq!(
            encode(CodecId::QuantizedPoints, &img, &mut Vec::new()),
            Err(CodecError::NotADepthCodec(CodecId::QuantizedPoints))
        );
        assert!(matches!(
            decode(CodecId::Raw16, &[0; 31], 4, 4),
            Err(CodecError::Truncated(_))
        ));
        assert!(matches!(
            decode(CodecId::Raw16, &[0; 33], 4, 4),
            Err(CodecError::Trailing { extra: 1 })
        ));
    }

    #[test]
    fn truncated_or_extended_payloads_are_errors() {
        let img = synthetic_frame(96, 64, 5);
        for codec in [CodecId::DepthLossless, CodecId::DepthSensorPrecision] {
            let mut out = Vec::new();
            encode(codec, &img, &mut out).unwrap();
            for cut in 0..out.len() {
                assert!(
                    decode(codec, &out[..cut], 96, 64).is_err(),
                    "{codec:?} cut at {cut} of {}",
                    out.len()
                );
            }
            let mut longer = out.clone();
            longer.push(0);
            assert!(
                matches!(
                    decode(codec, &longer, 96, 64),
                    Err(CodecError::Trailing { extra: 1 })
                ),
                "{codec:?}"
            );
            // The wrong size is an error too (or at least never a panic).
            let _ = decode(codec, &out, 64, 96);
        }
    }

    #[test]
    fn lattice_depth_is_histogram_packed_and_checked() {
        // Structured-light/stereo depth sits on a lattice of values: packing kicks in.
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let data: Vec<u16> = (0..64 * 48)
            .map(|i| {
                if rng.gen_bool(0.05) {
                    0
                } else {
                    1000 + 7 * ((i % 64) / 3 + (i / 64) / 4) as u16 + 7 * rng.gen_range(0..2)
                }
            })
            .collect();
        let img = DepthImage {
            width: 64,
            height: 48,
            depth_unit_m: 0.001,
            data,
        };
        for codec in [CodecId::DepthLossless, CodecId::DepthSensorPrecision] {
            let mut out = Vec::new();
            encode(codec, &img, &mut out).unwrap();
            let flag = if codec == CodecId::DepthLossless {
                out[1]
            } else {
                out[5]
            };
            assert_eq!(flag, 1, "{codec:?} packed");
            let back = decode(codec, &out, 64, 48).unwrap();
            if codec == CodecId::DepthLossless {
                assert_eq!(back, img.data);
            }
            for cut in 0..out.len() {
                assert!(
                    decode(codec, &out[..cut], 64, 48).is_err(),
                    "{codec:?} cut {cut}"
                );
            }
            for _ in 0..500 {
                let mut b = out.clone();
                let i = rng.gen_range(0..b.len());
                b[i] ^= 1 << rng.gen_range(0..8);
                let _ = decode(codec, &b, 64, 48);
            }
        }
    }

    #[test]
    fn garbage_never_panics() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let img = synthetic_frame(64, 48, 6);
        let mut good = Vec::new();
        encode(CodecId::DepthLossless, &img, &mut good).unwrap();
        for round in 0..3000 {
            let len = rng.gen_range(0..600);
            let mut buf = vec![0u8; len];
            rng.fill_bytes(&mut buf);
            if round % 2 == 0 && !good.is_empty() {
                // Mutate a valid payload: bit flips deep inside exercise the decoder past the header.
                buf = good.clone();
                for _ in 0..rng.gen_range(1..4) {
                    let i = rng.gen_range(0..buf.len());
                    buf[i] ^= 1 << rng.gen_range(0..8);
                }
            }
            let (w, h) = (rng.gen_range(1..100), rng.gen_range(1..100));
            for codec in CodecId::ALL {
                let _ = decode(codec, &buf, w, h);
                let _ = decode(codec, &buf, 64, 48);
            }
            let _ = decode_points(&buf);
        }
    }

    #[test]
    fn points_round_trip_within_half_a_step() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<[f32; 3]> = (0..5000)
            .map(|_| {
                [
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(0.1..8.0),
                ]
            })
            .collect();
        let mut out = Vec::new();
        encode_points(&pts, 0.001, &mut out).unwrap();
        let back = decode_points(&out).unwrap();
        assert_eq!(back.len(), pts.len());
        for (a, b) in pts.iter().zip(&back) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() <= 0.0005 + 1e-6, "{a:?} {b:?}");
            }
        }
        assert!(encode_points(&[[f32::NAN, 0.0, 1.0]], 0.001, &mut out).is_err());
        assert!(encode_points(&pts, 0.0, &mut out).is_err());
        assert!(decode_points(&out[..5]).is_err());
        encode_points(&pts, 0.001, &mut out).unwrap();
        for cut in (9..out.len()).step_by(97) {
            assert!(decode_points(&out[..cut]).is_err(), "cut {cut}");
        }
    }

    #[test]
    fn decimation_keeps_rays() {
        let intr = Intrinsics::d435_848x480();
        let img = synthetic_frame(848, 480, 8);
        let (d, di) = decimate(&img, &intr, 2);
        assert_eq!((d.width, d.height, d.data.len()), (424, 240, 424 * 240));
        assert_eq!(d.data[10 * 424 + 7], img.data[20 * 848 + 14]);
        // Ray through original pixel (14, 20) equals ray through decimated pixel (7, 10).
        let r0 = (14.0 - intr.ppx) / intr.fx;
        let r1 = (7.0 - di.ppx) / di.fx;
        assert!((r0 - r1).abs() < 1e-6);
    }
}
