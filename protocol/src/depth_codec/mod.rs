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
//!
//! This module is the public façade: [`CodecId`]'s names, [`CodecError`],
//! [`DepthEncoder`]/[`DepthDecoder`] (the dispatch on the codec id, and the
//! payload version bytes), [`encode`]/[`decode`], [`decode_frame`] and
//! [`checked_pixels`]. The codecs live in submodules, re-exported here:
//!
//! - `lossless`: the lossless depth coder, by layer (hole mask, prediction,
//!   rANS, bit I/O, CPU feature dispatch).
//! - `sensor_precision`: the sensor-precision bound and quantizer.
//! - `points`: quantized points.
//! - `decimate`: decimation with matching intrinsics.
//! - `synthetic` (feature `test-utils`, and this crate's tests): the
//!   synthetic D435-like depth frame.

mod decimate;
mod lossless;
mod points;
mod sensor_precision;
#[cfg(any(test, feature = "test-utils"))]
mod synthetic;
#[cfg(test)]
mod tests;

pub use decimate::decimate;
pub use points::{decode_points, encode_points};
pub use sensor_precision::sensor_precision_bound_m;
#[cfg(any(test, feature = "test-utils"))]
pub use synthetic::synthetic_frame;

pub use lossless::CpuLevel;

/// Caps the x86-64 level whose code the calling thread's lossless and
/// sensor-precision coders run ([`CpuLevel::V3`], the default, lets the CPU
/// pick its best). For measuring what an older CPU runs, such as the rover's
/// Apollo Lake board ([`CpuLevel::V2`]); the bytes are the same at every level.
pub fn set_cpu_level_cap(cap: CpuLevel) {
    lossless::LEVEL_CAP.with(|c| c.set(cap));
}

/// The level the calling thread's coders run now: this CPU's best under the thread's cap.
pub fn cpu_level() -> CpuLevel {
    lossless::cpu_level()
}

use crate::camera::{DepthImage, MAX_PIXELS};
use crate::messages::{CloudFrame, CodecId};
use sensor_precision::Quantizer;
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
    quantizer: Quantizer,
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
                let q = &mut self.quantizer;
                q.quantize(&img.data, img.depth_unit_m);
                out.push(SENSOR_VERSION);
                out.extend_from_slice(&img.depth_unit_m.to_le_bytes());
                // The reconstructed image uses few distinct values: histogram packing in
                // the lossless coder sends them as its value table and codes level indices
                // (straight from the raw values, in one pass).
                lossless::encode_levels(&img.data, &q.index, &q.levels, None, img.width as usize, out, &mut self.scratch);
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

/// Lossless payload format version (2: four-state 64-bit rANS, 12-bit
/// probabilities; 3: the hole mask coded row against row).
const LOSSLESS_VERSION: u8 = 3;
/// Sensor-precision payload format version (4: the lossless coder of version 3).
const SENSOR_VERSION: u8 = 4;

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
