//! Tests of the façade across codecs: round trips, sizes, truncation, packing, garbage.

use super::*;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub(super) fn frames() -> Vec<DepthImage> {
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
        // The rounds take each level's code path in turn (see `lossless::simd`).
        let level = [CpuLevel::V3, CpuLevel::V2, CpuLevel::Baseline][round % 3];
        set_cpu_level_cap(level);
        for codec in CodecId::ALL {
            let _ = decode(codec, &buf, w, h);
            let _ = decode(codec, &buf, 64, 48);
        }
        let _ = decode_points(&buf);
    }
    set_cpu_level_cap(CpuLevel::V3);
}
