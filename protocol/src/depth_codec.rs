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
use std::cell::RefCell;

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

/// Encodes depth images, keeping its scratch buffers between frames: a stream
/// of frames of one size allocates nothing after the first (keep one per stream).
#[derive(Default)]
pub struct DepthEncoder {
    scratch: lossless::EncScratch,
    recon: Vec<u16>,
}

impl DepthEncoder {
    /// An encoder with empty scratch buffers.
    pub fn new() -> DepthEncoder {
        DepthEncoder::default()
    }

    /// Encodes `img` with `codec`, replacing the contents of `out`.
    pub fn encode(
        &mut self,
        codec: CodecId,
        img: &DepthImage,
        out: &mut Vec<u8>,
    ) -> Result<(), CodecError> {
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
                lossless::encode_packed(&img.data, img.width as usize, out, &mut self.scratch);
            }
            CodecId::DepthSensorPrecision => {
                if !(img.depth_unit_m.is_finite() && img.depth_unit_m > 0.0) {
                    return Err(CodecError::Invalid(
                        "depth unit must be a positive number of metres",
                    ));
                }
                let q = quantizer(&img.data, img.depth_unit_m);
                self.recon.clear();
                self.recon.extend(img.data.iter().map(|&v| q[v as usize]));
                out.push(SENSOR_VERSION);
                out.extend_from_slice(&img.depth_unit_m.to_le_bytes());
                // The reconstructed image uses few distinct values: histogram packing in
                // the lossless coder sends them as its value table and codes level indices.
                lossless::encode_packed(&self.recon, img.width as usize, out, &mut self.scratch);
            }
            CodecId::QuantizedPoints => return Err(CodecError::NotADepthCodec(codec)),
        }
        Ok(())
    }
}

/// Decodes depth payloads, keeping its scratch buffers between frames (keep one per stream).
#[derive(Default)]
pub struct DepthDecoder {
    scratch: lossless::DecScratch,
}

/// A codec payload's body after its format-version byte, which must be `version`.
fn versioned_body<'a>(payload: &'a [u8], version: u8, what: &'static str, empty: &'static str) -> Result<&'a [u8], CodecError> {
    let (&ver, body) = payload.split_first().ok_or(CodecError::Truncated(empty))?;
    if ver != version {
        return Err(CodecError::Version { what, version: ver });
    }
    Ok(body)
}

impl DepthDecoder {
    /// A decoder with empty scratch buffers.
    pub fn new() -> DepthDecoder {
        DepthDecoder::default()
    }

    /// Decodes a `width`×`height` depth payload made by [`encode`] with `codec`.
    pub fn decode(
        &mut self,
        codec: CodecId,
        payload: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Vec<u16>, CodecError> {
        let mut out = Vec::new();
        self.decode_into(codec, payload, width, height, &mut out)?;
        Ok(out)
    }

    /// Like [`DepthDecoder::decode`], into `out` (resized to `width × height`;
    /// reusing it saves an allocation per frame). `out` is unspecified after an error.
    pub fn decode_into(
        &mut self,
        codec: CodecId,
        payload: &[u8],
        width: u32,
        height: u32,
        out: &mut Vec<u16>,
    ) -> Result<(), CodecError> {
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
                out.clear();
                out.extend(
                    payload
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]])),
                );
                Ok(())
            }
            CodecId::DepthLossless => {
                let body = versioned_body(payload, LOSSLESS_VERSION, "lossless depth", "empty lossless payload")?;
                lossless::decode_packed(
                    body,
                    width as usize,
                    n,
                    u16::MAX as u32,
                    out,
                    &mut self.scratch,
                )
            }
            CodecId::DepthSensorPrecision => {
                let body = versioned_body(payload, SENSOR_VERSION, "sensor-precision depth", "empty sensor-precision payload")?;
                if body.len() < 4 {
                    return Err(CodecError::Truncated("sensor-precision header"));
                }
                let unit = f32::from_le_bytes([body[0], body[1], body[2], body[3]]);
                if !(unit.is_finite() && unit > 0.0) {
                    return Err(CodecError::Corrupt(
                        "sensor-precision depth unit is not a positive number",
                    ));
                }
                lossless::decode_packed(
                    &body[4..],
                    width as usize,
                    n,
                    u16::MAX as u32,
                    out,
                    &mut self.scratch,
                )
            }
            CodecId::QuantizedPoints => Err(CodecError::NotADepthCodec(codec)),
        }
    }
}

thread_local! {
    // Scratch for the free functions: one coder per thread, reused across calls.
    static ENCODER: RefCell<DepthEncoder> = RefCell::new(DepthEncoder::new());
    static DECODER: RefCell<DepthDecoder> = RefCell::new(DepthDecoder::new());
}

/// Encodes `img` with `codec`, replacing the contents of `out` (with this
/// thread's [`DepthEncoder`], whose scratch buffers stay allocated).
pub fn encode(codec: CodecId, img: &DepthImage, out: &mut Vec<u8>) -> Result<(), CodecError> {
    ENCODER.with(|e| match e.try_borrow_mut() {
        Ok(mut e) => e.encode(codec, img, out),
        Err(_) => DepthEncoder::new().encode(codec, img, out),
    })
}

/// Decodes a `width`×`height` depth payload made by [`encode`] with `codec`
/// (with this thread's [`DepthDecoder`], whose scratch buffers stay allocated).
pub fn decode(
    codec: CodecId,
    payload: &[u8],
    width: u32,
    height: u32,
) -> Result<Vec<u16>, CodecError> {
    DECODER.with(|d| match d.try_borrow_mut() {
        Ok(mut d) => d.decode(codec, payload, width, height),
        Err(_) => DepthDecoder::new().decode(codec, payload, width, height),
    })
}

/// Lossless payload format version (2: four-state 64-bit rANS, 12-bit probabilities).
const LOSSLESS_VERSION: u8 = 2;
/// Sensor-precision payload format version (3: the lossless coder of version 2).
const SENSOR_VERSION: u8 = 3;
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
    let mut out = DepthImage { width: 0, height: 0, depth_unit_m, data: Vec::new() };
    DECODER.with(|d| match d.try_borrow_mut() {
        Ok(mut d) => decode_frame_into(&mut d, frame, depth_unit_m, &mut out),
        Err(_) => decode_frame_into(&mut DepthDecoder::new(), frame, depth_unit_m, &mut out),
    })?;
    Ok(out)
}

/// [`decode_frame`] into an image and decoder the caller keeps, so a stream
/// of frames reuses their buffers. On error `out` is left empty (0×0), never
/// holding a stale size.
pub fn decode_frame_into(
    decoder: &mut DepthDecoder,
    frame: &CloudFrame,
    depth_unit_m: f32,
    out: &mut DepthImage,
) -> Result<(), CodecError> {
    out.width = 0;
    out.height = 0;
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
    decoder.decode_into(frame.codec, &frame.payload, frame.width, frame.height, &mut out.data)?;
    out.width = frame.width;
    out.height = frame.height;
    out.depth_unit_m = depth_unit_m;
    Ok(())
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
/// Payload ([`encode_packed`]): `packed:u8 | [value table] | mask_len:u32 | mask |
/// bits_len:u32 | pad:u8 | bits | tables | rans`.
/// - value table (when packed): the sorted distinct values, as varint deltas;
///   the image is then coded as indices into it (histogram packing).
/// - `mask`: MSB-first bit stream of the hole mask as alternating valid/hole
///   run lengths (adaptive Golomb-Rice).
/// - `bits`: MSB-first bit stream, after `pad` (< 8) zero bits: per valid pixel
///   in raster order, the escape code (Exp-Golomb) and low bits of its residual.
///   The encoder writes it back to front, in its one pass over the symbols.
/// - `tables`: per context, the low-bit shift and the rANS frequencies (varints).
/// - `rans`: four interleaved rANS states (u64 each, 12-bit probabilities,
///   states in [2^20, 2^52)), then the 32-bit little-endian renormalisation
///   words, of the residual symbols, each coded with its context's static,
///   per-frame distribution; symbol `k` (raster order of the valid pixels)
///   uses state `k mod 4`.
///
/// Prediction: MED (`median(a, b, a + b − c)`) from the left, up and up-left
/// neighbours when all are valid (no LOCO-I bias correction: it shifts
/// predictions off the discrete depth levels stereo and structured-light
/// cameras produce, which costs far more than it gains); next to holes, the
/// nearest valid neighbour. Context: the bucketed gradient activity of the row
/// above. Encode makes a statistics pass then codes; decode is one pass.
///
/// Speed: both sides walk the valid runs of each row (no per-pixel hole test),
/// take each row's contexts from the row above in a pass the compiler
/// vectorizes, and keep four rANS states in flight; the decoding table is
/// indexed by context and slot and gives the symbol's frequency, offset and
/// (when there are no low bits) residual in one load. The hot loops are also
/// compiled for x86-64-v3 (AVX2, BMI2) and picked at run time; there the
/// decoder keeps MED's serial chain in SSE4.1 registers.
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
    const PROB_BITS: u32 = 12;
    const PROB_SCALE: u32 = 1 << PROB_BITS;
    const SLOT_MASK: u64 = PROB_SCALE as u64 - 1;
    /// Interleaved rANS states.
    const LANES: usize = 4;
    /// rANS states stay in [L, 2^52), renormalising 32 bits at a time. Below
    /// 2^52 a 64-bit reciprocal divides exactly by any frequency ≤ 2^12 without
    /// a shift.
    const RANS_L: u64 = 1 << 20;
    const RANS_TOP: u64 = RANS_L << 32;
    /// Largest low-bit shift.
    const MAX_SHIFT: u32 = 16;
    /// Largest mapped residual: |v − pred| ≤ 65535 (the first prediction may be 0).
    const MAX_M: u32 = 2 * 65535;
    /// Residual histogram: exact bins below EXACT, then one bin per octave.
    const EXACT: usize = 1024;
    const HIST: usize = EXACT + 8;
    /// Largest shift whose symbol counts the histogram gives exactly (ESC << s ≤ EXACT).
    const MAX_HIST_SHIFT: u32 = 6;
    /// Decoding-table entry: frequency (13 bits) | slot − start (12 bits) | the
    /// symbol (4 bits) or, without low bits, the residual (signed, 7 bits).
    const E_FREQ: u32 = 0x1fff;
    const E_BIAS_SHIFT: u32 = 13;
    const E_SYM_SHIFT: u32 = 25;

    /// Scratch buffers of the encoder, kept between frames.
    #[derive(Default)]
    pub(super) struct EncScratch {
        seen: Vec<u8>,
        map: Vec<u16>,
        idx: Vec<u16>,
        runs: Vec<(u32, u32)>,
        mrow: Vec<u32>,
        zero: Vec<u16>,
        ms: Vec<u32>,
        hist: Vec<[[u32; 4]; HIST]>,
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

    /// What a row's pixels need from the row above, for a pixel whose left
    /// neighbour `a` is valid: the context (as its decoding-table offset), and
    /// `b` and `b − c` for MED, zeroed when `b` or `c` is a hole, which makes
    /// MED give `a`.
    #[derive(Default)]
    struct RowCtx {
        t: Vec<Term>,
    }

    /// One pixel's [`RowCtx`] terms.
    #[derive(Clone, Copy, Default, Debug, PartialEq)]
    struct Term {
        off: u32,
        b: i32,
        bc: i32,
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
        fn fill(&mut self, up: &[u16]) {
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
    const CTX_BITS: u32 = 5;

    /// A mapped residual (< 2^17) and its context (< 2^CTX_BITS) in one word, so
    /// the encoder's passes load, store and keep live one value per symbol.
    #[inline(always)]
    fn pack(m: u32, c: u32) -> u32 {
        (m << CTX_BITS) | c
    }

    /// The mapped residual and context of a [`pack`]ed word.
    #[inline(always)]
    fn unpack(mc: u32) -> (u32, usize) {
        (mc >> CTX_BITS, (mc & ((1 << CTX_BITS) - 1)) as usize)
    }

    /// The encoder's [`pack`]ed residuals and contexts of row `cur` below `up`,
    /// for every pixel as if its left neighbour were valid (the caller redoes
    /// run starts), in one pass the compiler vectorizes.
    #[inline(always)]
    fn residual_row(up: &[u16], cur: &[u16], mc: &mut Vec<u32>) {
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

    struct BitWriter {
        out: Vec<u8>,
        acc: u64,
        n: u32,
    }

    impl BitWriter {
        /// Appends the low `len` (≤ 32) bits of `v` (which has no higher bits), most significant first.
        #[inline(always)]
        fn put(&mut self, v: u32, len: u32) {
            // n < 32 on entry, so n + len < 64.
            self.acc = (self.acc << len) | v as u64;
            self.n += len;
            if self.n >= 32 {
                self.n -= 32;
                self.out
                    .extend_from_slice(&((self.acc >> self.n) as u32).to_be_bytes());
            }
        }
        /// Golomb-Rice code of `m` with parameter `k`, escaping large quotients to `raw` bits.
        fn rice(&mut self, m: u32, k: u32, raw: u32) {
            let q = m >> k;
            if q < LIMIT && q + 1 + k <= 32 {
                // The unary part's closing 1 and the low bits in one write.
                self.put((1 << k) | (m & ((1 << k) - 1)), q + 1 + k);
            } else if q < LIMIT {
                self.put(1, q + 1);
                self.put(m & ((1 << k) - 1), k);
            } else {
                self.put(1, LIMIT + 1);
                self.put(m, raw);
            }
        }
        fn finish(mut self) -> Vec<u8> {
            while self.n >= 8 {
                self.n -= 8;
                self.out.push((self.acc >> self.n) as u8);
            }
            if self.n > 0 {
                self.out.push((self.acc << (8 - self.n)) as u8);
            }
            self.out
        }
    }

    /// MSB-first bit reader with a 64-bit buffer; past the end it reads zeros
    /// (and `overrun` says so).
    #[derive(Clone, Copy)]
    struct BitReader<'a> {
        buf: &'a [u8],
        /// Next byte of `buf` to load (counts the zeros loaded past the end too).
        next: usize,
        /// Unread bits, most significant first: `cnt` valid ones, zeros below.
        acc: u64,
        cnt: u32,
    }

    impl<'a> BitReader<'a> {
        fn new(buf: &'a [u8]) -> BitReader<'a> {
            let mut r = BitReader {
                buf,
                next: 0,
                acc: 0,
                cnt: 0,
            };
            r.refill();
            r.refill();
            r
        }
        /// Makes at least 33 bits available.
        #[inline(always)]
        fn refill(&mut self) {
            if self.cnt <= 32 {
                let w = match self.buf.get(self.next..self.next + 4) {
                    Some(b) => u32::from_be_bytes(b.try_into().unwrap()),
                    None => tail_word(self.buf, self.next),
                };
                self.acc |= (w as u64) << (32 - self.cnt);
                self.cnt += 32;
                self.next += 4;
            }
        }

        /// Drops `len` (≤ cnt) bits.
        #[inline(always)]
        fn skip(&mut self, len: u32) {
            self.acc <<= len;
            self.cnt -= len;
        }
        /// The next `len` (≤ 32, ≤ cnt) bits; 0 for `len` 0.
        #[inline(always)]
        fn get(&mut self, len: u32) -> u32 {
            let v = ((self.acc >> 1) >> (63 - len)) as u32;
            self.skip(len);
            v
        }
        fn rice(&mut self, k: u32, raw: u32) -> u32 {
            self.refill();
            let lz = self.acc.leading_zeros();
            if lz < LIMIT {
                self.skip(lz + 1);
                self.refill();
                (lz << k) | self.get(k)
            } else {
                self.skip(LIMIT + 1);
                self.refill();
                self.get(raw)
            }
        }
        /// Exp-Golomb value, leaving at least 33 bits available.
        #[inline(always)]
        fn exp_golomb(&mut self) -> Result<u32, CodecError> {
            self.refill();
            let lz = self.acc.leading_zeros();
            if lz > 20 {
                return Err(CodecError::Corrupt("escape code too long"));
            }
            self.skip(lz);
            self.refill();
            let v = self.get(lz + 1) - 1;
            self.refill();
            Ok(v)
        }
        /// Bits read so far.
        fn pos(&self) -> u64 {
            self.next as u64 * 8 - self.cnt as u64
        }
        fn overrun(&self) -> bool {
            self.pos() > self.buf.len() as u64 * 8
        }
    }

    /// The (zero-padded) big-endian word at `buf[next..]`, near or past the end.
    /// A free function with plain arguments, so the reader stays in registers.
    #[cold]
    fn tail_word(buf: &[u8], next: usize) -> u32 {
        let mut t = [0u8; 4];
        let tail = buf.get(next..).unwrap_or(&[]);
        t[..tail.len()].copy_from_slice(tail);
        u32::from_be_bytes(t)
    }

    /// Prediction and context of the first pixel of a valid run starting at
    /// `x0` (its left neighbour is a hole or outside): the nearest valid of up,
    /// up-left, up-right, else the last valid pixel coded.
    #[inline(always)]
    fn first_prediction(up: &[u16], x0: usize, last: i32) -> (i32, usize) {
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
    fn med(a: i32, b: i32, bc: i32) -> i32 {
        a.wrapping_add(bc).max(a.min(b)).min(a.max(b))
    }

    #[inline(always)]
    fn zigzag(e: i32) -> u32 {
        ((e << 1) ^ (e >> 31)) as u32
    }

    #[inline(always)]
    fn unzigzag(m: u32) -> i32 {
        ((m >> 1) as i32) ^ -((m & 1) as i32)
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
    fn find_valid_runs(img: &[u16], runs: &mut Vec<(u32, u32)>) {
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
    fn write_mask(runs: &[(u32, u32)], n: usize, bw: &mut BitWriter) {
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
    fn read_mask(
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
    fn next_run(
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

    /// The low-bit shift with the fewest estimated bits for one context's
    /// residual histogram (entropy of the symbols + escape codes + low bits).
    fn choose_shift(h: &[u32; HIST]) -> u32 {
        let mut pre = [0u64; EXACT + 1];
        for m in 0..EXACT {
            pre[m + 1] = pre[m] + h[m] as u64;
        }
        let octaves = &h[EXACT..];
        let total = pre[EXACT] + octaves.iter().map(|&k| k as u64).sum::<u64>();
        if total == 0 {
            return 0;
        }
        // How many residuals are < t (spread evenly within an octave bin).
        let cum = |t: u64| -> f64 {
            if t <= EXACT as u64 {
                return pre[t as usize] as f64;
            }
            let mut acc = pre[EXACT] as f64;
            for (i, &k) in octaves.iter().enumerate() {
                let lo = (EXACT as u64) << i;
                if t >= 2 * lo {
                    acc += k as f64;
                } else {
                    acc += k as f64 * (t - lo) as f64 / lo as f64;
                    break;
                }
            }
            acc
        };
        let n = total as f64;
        let mut best = (f64::INFINITY, 0u32);
        for s in 0..=MAX_SHIFT {
            let mut bits = n * s as f64;
            let mut prev = 0.0;
            for q in 1..=SYMBOLS as u64 {
                let c = if q == SYMBOLS as u64 { n } else { cum(q << s) };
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
                bits += (cum(hi) - cum(lo)) * (2 * j + 1) as f64;
                j += 1;
            }
            if bits < best.0 {
                best = (bits, s);
            }
        }
        best.1
    }

    /// A symbol's rANS encoding constants: `x / freq` is `mulhi(x, rcp)` for every
    /// state below 2^52 (ryg_rans's reciprocal form, without its shift).
    #[derive(Clone, Copy, Default)]
    struct EncSym {
        x_max: u64,
        rcp: u64,
        bias: u64,
        cmpl: u64,
    }

    impl EncSym {
        fn new(start: u32, freq: u32) -> EncSym {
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
        fn put(&self, x: &mut u64, words: &mut [u32], nw: &mut usize) {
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
        let distinct: u32 = seen.iter().map(|&b| b as u32).sum();
        let lo = seen.iter().position(|&b| b != 0);
        let hi = seen.iter().rposition(|&b| b != 0);
        let (lo, hi) = match (lo, hi) {
            (Some(lo), Some(hi)) => (lo, hi),
            _ => (1, 0),
        };
        let span = (hi + 1).saturating_sub(lo) as u32;
        // Pack when at most half the range is used and the table is small next to the image.
        if distinct == 0 || distinct * 2 > span || distinct as usize * 8 > img.len() {
            out.push(0);
            encode(img, w, out, s);
            return;
        }
        out.push(1);
        put_varint(out, distinct);
        s.map.resize(1 << 16, 0);
        let map: &mut [u16; 1 << 16] = s.map.as_mut_slice().try_into().unwrap();
        map[0] = 0;
        let (mut prev, mut k) = (0u32, 0u16);
        for v in lo..=hi {
            if seen[v] != 0 {
                put_varint(out, v as u32 - prev);
                prev = v as u32;
                k += 1;
                map[v] = k;
            }
        }
        let mut idx = std::mem::take(&mut s.idx);
        idx.clear();
        idx.extend(img.iter().map(|&v| map[v as usize]));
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
                // A full-size table needs no bounds checks (the decoder keeps indices ≤ count).
                let mut table = std::mem::take(&mut s.table);
                table.clear();
                table.resize(1 << 16, 0);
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
                    idx.clear();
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

    /// Whether this CPU has x86-64-v3's AVX2, BMI1/2 and LZCNT (the hot loops
    /// are compiled twice: for the baseline and for these).
    #[cfg(target_arch = "x86_64")]
    fn has_v3() -> bool {
        #[cfg(test)]
        if tests::BASELINE_ONLY.with(|b| b.get()) {
            return false;
        }
        std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("bmi1")
            && std::is_x86_feature_detected!("bmi2")
            && std::is_x86_feature_detected!("lzcnt")
    }

    /// Appends the coded image to `out`.
    pub(super) fn encode(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
        #[cfg(target_arch = "x86_64")]
        if has_v3() {
            // SAFETY: the CPU has the features `encode_v3` is compiled for.
            return unsafe { encode_v3(img, w, out, s) };
        }
        encode_impl(img, w, out, s)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
    fn encode_v3(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
        encode_impl(img, w, out, s)
    }

    #[inline(always)]
    fn encode_impl(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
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
        write_mask(&s.runs, n, &mut bw);
        let nvalid: usize = s.runs.iter().map(|&(a, b)| (b - a) as usize).sum();
        // Pass 1 writes every element: no need to zero what is kept from the last frame.
        s.ms.resize(nvalid, 0);
        // One histogram per packable context, so a context index needs no bounds
        // check; only the CONTEXTS used are cleared and read.
        s.hist.resize(1 << CTX_BITS, [[0; 4]; HIST]);
        s.hist[..CONTEXTS].fill([[0; 4]; HIST]);
        s.zero.clear();
        s.zero.resize(w, 0);
        // Pass 1: residuals, contexts and per-context histograms.
        {
            let ms = &mut s.ms[..];
            let hist: &mut [_; 1 << CTX_BITS] = (&mut s.hist[..]).try_into().unwrap();
            let mrow = &mut s.mrow;
            let (mut k, mut last, mut j) = (0usize, 0i32, 0usize);
            for y in 0..h {
                let cur = &img[y * w..(y + 1) * w];
                let up = if y == 0 { &s.zero[..] } else { &img[(y - 1) * w..y * w] };
                residual_row(up, cur, mrow);
                let mut from = y * w;
                while let Some((x0, x1)) = next_run(&s.runs, &mut j, &mut from, y * w + w, y * w) {
                    let (pred, ctx) = first_prediction(up, x0, last);
                    mrow[x0] = pack(zigzag(cur[x0] as i32 - pred), ctx as u32);
                    let k1 = k + x1 - x0;
                    // Four interleaved copies of each bin: runs of equal residuals
                    // would otherwise wait on each other's increments.
                    for (i, (&mc, o)) in mrow[x0..x1].iter().zip(&mut ms[k..k1]).enumerate() {
                        *o = mc;
                        let (m, c) = unpack(mc);
                        let h = &mut hist[c];
                        let bin = if m < EXACT as u32 {
                            m as usize
                        } else {
                            (EXACT - 10 + m.ilog2() as usize).min(HIST - 1)
                        };
                        h[bin][i & 3] += 1;
                    }
                    k = k1;
                    last = cur[x1 - 1] as i32;
                }
            }
        }
        let ms = &s.ms[..];
        let hist: Vec<[u32; HIST]> = s.hist[..CONTEXTS]
            .iter()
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
        let any_bits = (0..CONTEXTS).any(|c| shift[c] > 0 || counts[c][ESC as usize] > 0);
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
        macro_rules! code {
            ($mc:expr, $x:expr) => {{
                let (m, c) = unpack($mc);
                let sh = shift[c];
                let q = m >> sh;
                if any_bits {
                    // Decoding order: escape code, then low bits; prepended in reverse.
                    prepend!(m & ((1 << sh) - 1), sh);
                    if q >= ESC {
                        let v = q - ESC + 1;
                        let len = 32 - v.leading_zeros();
                        prepend!(v, len);
                        prepend!(0, len - 1);
                    }
                }
                syms[c * SYMBOLS + q.min(ESC) as usize].put(&mut $x, words, &mut nw);
            }};
        }
        let mut x = [RANS_L; LANES];
        // The last len mod LANES symbols first, then whole groups (symbol k on state k mod LANES).
        let whole = ms.len() - ms.len() % LANES;
        for (i, &mc) in ms[whole..].iter().enumerate().rev() {
            code!(mc, x[i % LANES]);
        }
        let [mut x0, mut x1, mut x2, mut x3] = x;
        for mc in ms[..whole].chunks_exact(LANES).rev() {
            code!(mc[3], x3);
            code!(mc[2], x2);
            code!(mc[1], x1);
            code!(mc[0], x0);
        }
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
        for st in [x0, x1, x2, x3] {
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
        read_mask(&mut mr, n, &mut s.runs)?;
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
                // With low bits the entry carries the symbol, else the residual itself.
                let top = if any_bits {
                    (sym as u32) << E_SYM_SHIFT
                } else {
                    (unzigzag(sym as u32) << E_SYM_SHIFT) as u32
                };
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
        // Holes are zero; the decoder writes every valid pixel.
        let mut end = 0usize;
        for &(a, b) in &s.runs {
            out[end..a as usize].fill(0);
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
        if any_bits {
            d.run::<true>(&mut br, &mut s.row)?;
        } else {
            d.run::<false>(&mut br, &mut s.row)?;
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

    /// The per-pixel part of the decoder.
    struct Body<'a> {
        out: &'a mut [u16],
        w: usize,
        runs: &'a [(u32, u32)],
        /// Per context, 2^PROB_BITS decoding-table entries indexed by slot.
        tab: &'a [u32],
        shift: &'a [u32; 32],
        rans: &'a [u8],
        /// Read position in `rans`.
        rp: usize,
        x: [u64; LANES],
        zero: &'a [u16],
        max: u32,
    }

    impl Body<'_> {
        /// Decodes every valid pixel; `BITS` when the bit stream has escapes or low bits.
        fn run<const BITS: bool>(
            &mut self,
            bits: &mut BitReader,
            row: &mut RowCtx,
        ) -> Result<(), CodecError> {
            #[cfg(target_arch = "x86_64")]
            if has_v3() {
                // SAFETY: the CPU has the features `run_v3` is compiled for.
                return unsafe { self.run_v3::<BITS>(bits, row) };
            }
            self.run_impl::<BITS, false>(bits, row)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
        fn run_v3<const BITS: bool>(
            &mut self,
            bits: &mut BitReader,
            row: &mut RowCtx,
        ) -> Result<(), CodecError> {
            self.run_impl::<BITS, true>(bits, row)
        }

        #[inline(always)]
        fn run_impl<const BITS: bool, const SIMD: bool>(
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
            let shift: [u32; 32] = *self.shift;
            let mut rp = self.rp;
            let [mut x0, mut x1, mut x2, mut x3] = self.x;
            let (mut last, mut j) = (0i32, 0usize);
            // The residual of the next symbol, from state x0 with the context whose
            // table starts at `off`; then the states rotate.
            macro_rules! residual {
                ($off:expr) => {{
                    let off = $off as usize;
                    let e = tab[off | (x0 & SLOT_MASK) as usize];
                    let mut nx = (e & E_FREQ) as u64 * (x0 >> PROB_BITS)
                        + ((e >> E_BIAS_SHIFT) & (PROB_SCALE - 1)) as u64;
                    if nx < RANS_L {
                        let Some(b) = rans.get(rp..rp + 4) else {
                            return Err(CodecError::Truncated("rANS stream ends early"));
                        };
                        nx = (nx << 32) | u32::from_le_bytes(b.try_into().unwrap()) as u64;
                        rp += 4;
                    }
                    (x0, x1, x2, x3) = (x1, x2, x3, nx);
                    if BITS {
                        br.refill();
                        let mut q = e >> E_SYM_SHIFT;
                        if q == ESC {
                            q += br.exp_golomb()?;
                        }
                        let sh = shift[(off >> PROB_BITS) & 31];
                        unzigzag((q << sh) | br.get(sh))
                    } else {
                        e as i32 >> E_SYM_SHIFT
                    }
                }};
            }
            for y in 0..h {
                let (done, rest) = self.out.split_at_mut(y * w);
                let cur = &mut rest[..w];
                let up: &[u16] = if y == 0 { self.zero } else { &done[(y - 1) * w..] };
                row.fill(up);
                let mut valid = 0usize;
                let mut from = y * w;
                while let Some((xs, xe)) = next_run(runs, &mut j, &mut from, y * w + w, y * w) {
                    let (pred, ctx) = first_prediction(up, xs, last);
                    // `a`, the left neighbour, is the loop's one serial dependency:
                    // with SSE4.1 it stays in a vector register, where min and max
                    // take one cycle each.
                    let mut a = pred.wrapping_add(residual!(ctx << PROB_BITS));
                    cur[xs] = a as u16;
                    let it = cur[xs + 1..xe].iter_mut().zip(&row.t[xs + 1..xe]);
                    #[cfg(target_arch = "x86_64")]
                    if SIMD {
                        use std::arch::x86_64::*;
                        // SAFETY: SIMD is only set by `run_v3`, which runs on CPUs with SSE4.1.
                        unsafe {
                            let mut av = _mm_cvtsi32_si128(a);
                            for (o, t) in it {
                                let e = _mm_cvtsi32_si128(residual!(t.off));
                                let b = _mm_cvtsi32_si128(t.b);
                                let lo = _mm_min_epi32(av, b);
                                let hi = _mm_max_epi32(av, b);
                                let ab = _mm_add_epi32(av, _mm_cvtsi32_si128(t.bc));
                                av = _mm_add_epi32(_mm_min_epi32(_mm_max_epi32(ab, lo), hi), e);
                                *o = _mm_cvtsi128_si32(av) as u16;
                            }
                            a = _mm_cvtsi128_si32(av);
                        }
                        last = a;
                        valid += xe - xs;
                        continue;
                    }
                    for (o, t) in it {
                        let e = residual!(t.off);
                        a = med(a, t.b, t.bc).wrapping_add(e);
                        *o = a as u16;
                    }
                    last = a;
                    valid += xe - xs;
                }
                // Every valid pixel in 1..=max: the row's zeros are its holes.
                let (zeros, over) = cur
                    .iter()
                    .fold((0usize, false), |(z, o), &v| (z + (v == 0) as usize, o | (v as u32 > max)));
                if over || zeros != w - valid {
                    return Err(CodecError::Corrupt("decoded depth out of range"));
                }
                if BITS && br.overrun() {
                    return Err(CodecError::Truncated("bit stream ends early"));
                }
            }
            self.rp = rp;
            self.x = [x0, x1, x2, x3];
            *bits = br;
            Ok(())
        }
    }

    #[cfg(test)]
    pub(super) mod tests {
        use super::*;
        use crate::camera::DepthImage;
        use crate::depth_codec::{synthetic_frame, DepthDecoder, DepthEncoder};
        use crate::messages::CodecId;

        thread_local! {
            /// Makes this thread's coders take the baseline (non-x86-64-v3) code path.
            pub(in crate::depth_codec) static BASELINE_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
        }

        #[test]
        fn baseline_and_dispatched_code_paths_agree() {
            let mut frames = vec![synthetic_frame(848, 480, 1), synthetic_frame(61, 47, 2)];
            // Low-noise depth: no low bits (the other decoder specialisation).
            let mut smooth = synthetic_frame(200, 100, 3);
            for (i, v) in smooth.data.iter_mut().enumerate() {
                if *v != 0 {
                    *v = 1000 + (i % 200) as u16 / 8;
                }
            }
            frames.push(smooth);
            frames.push(DepthImage {
                width: 1,
                height: 9,
                depth_unit_m: 0.001,
                data: vec![65535, 1, 65535, 0, 1, 2, 0, 0, 40000],
            });
            for img in frames {
                for codec in [CodecId::DepthLossless, CodecId::DepthSensorPrecision] {
                    let mut payloads = Vec::new();
                    for baseline in [false, true] {
                        BASELINE_ONLY.with(|b| b.set(baseline));
                        let mut out = Vec::new();
                        DepthEncoder::new().encode(codec, &img, &mut out).unwrap();
                        payloads.push(out);
                    }
                    assert_eq!(payloads[0], payloads[1], "{codec:?} {}x{}", img.width, img.height);
                    let mut decoded = Vec::new();
                    for baseline in [false, true] {
                        BASELINE_ONLY.with(|b| b.set(baseline));
                        decoded.push(
                            DepthDecoder::new()
                                .decode(codec, &payloads[0], img.width, img.height)
                                .unwrap(),
                        );
                    }
                    BASELINE_ONLY.with(|b| b.set(false));
                    assert_eq!(decoded[0], decoded[1]);
                    if codec == CodecId::DepthLossless {
                        assert_eq!(decoded[0], img.data);
                    }
                }
            }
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
    // Each coordinate delta is 1..=5 varint bytes (|delta| < 2^32). The zstd
    // frame states its decompressed size: checked against the count before
    // anything is allocated, so a lying header costs nothing.
    let cap = (count as usize * 15).max(1);
    let stated = match zstd::zstd_safe::get_frame_content_size(&payload[9..]) {
        Ok(Some(n)) => n,
        _ => return Err(CodecError::Corrupt("quantized-points zstd stream has no content size")),
    };
    if stated > cap as u64 || stated < count * 3 {
        return Err(CodecError::Corrupt("quantized-points zstd content size does not match the point count"));
    }
    let raw = zstd::bulk::decompress(&payload[9..], stated as usize)
        .map_err(|_| CodecError::Corrupt("quantized-points zstd stream"))?;
    if (raw.len() as u64) < count * 3 {
        return Err(CodecError::Truncated("quantized-points data"));
    }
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
            // Half the rounds take the baseline code path (see `lossless::has_v3`).
            lossless::tests::BASELINE_ONLY.with(|b| b.set(round % 4 >= 2));
            for codec in CodecId::ALL {
                let _ = decode(codec, &buf, w, h);
                let _ = decode(codec, &buf, 64, 48);
            }
            let _ = decode_points(&buf);
        }
        lossless::tests::BASELINE_ONLY.with(|b| b.set(false));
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
