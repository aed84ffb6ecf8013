//! Quantized points for unorganized clouds ([`encode_points`]/[`decode_points`]):
//! a grid of `step` metres, deltas between consecutive points, zig-zag
//! varints, zstd.

use super::CodecError;
use crate::camera::MAX_PIXELS;

const POINTS_VERSION: u8 = 1;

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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
}
