//! Run-time CPU feature dispatch: the hot loops (the encoder, the decoder's
//! per-pixel loop) are compiled for the baseline and for x86-64-v3 (AVX2,
//! BMI1/2, LZCNT), and the variant is picked per call.

use super::bits::BitReader;
use super::pixels::Body;
use super::prediction::RowCtx;
use super::{encode_impl, EncScratch};
use crate::depth_codec::CodecError;

/// Whether this CPU has x86-64-v3's AVX2, BMI1/2 and LZCNT (the hot loops
/// are compiled twice: for the baseline and for these).
#[cfg(target_arch = "x86_64")]
fn has_v3() -> bool {
    if BASELINE_ONLY.with(|b| b.get()) {
        return false;
    }
    std::is_x86_feature_detected!("avx2")
        && std::is_x86_feature_detected!("bmi1")
        && std::is_x86_feature_detected!("bmi2")
        && std::is_x86_feature_detected!("lzcnt")
}

thread_local! {
    /// Makes this thread's coders take the baseline (non-x86-64-v3) code path.
    pub(in crate::depth_codec) static BASELINE_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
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

impl Body<'_> {
    /// Decodes every valid pixel, reading the bit stream as `BITS` says ([`super::pixels::BITS_NONE`] …).
    pub(super) fn run<const BITS: u8>(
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
    fn run_v3<const BITS: u8>(
        &mut self,
        bits: &mut BitReader,
        row: &mut RowCtx,
    ) -> Result<(), CodecError> {
        self.run_impl::<BITS, true>(bits, row)
    }
}

#[cfg(test)]
pub(super) mod tests {
    use crate::camera::DepthImage;
    use crate::depth_codec::{synthetic_frame, DepthDecoder, DepthEncoder};
    use crate::messages::CodecId;

    use super::BASELINE_ONLY;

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
}
