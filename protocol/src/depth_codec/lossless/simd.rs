//! Run-time CPU feature dispatch: the hot loops (the encoder, the decoder's
//! per-pixel loop) are compiled for three x86-64 levels and the best the CPU
//! has (and the thread's cap allows) is picked per call: the baseline;
//! x86-64-v2 (SSE4.2, POPCNT: the rover's Apollo Lake board has it; the
//! decoder's MED chain then runs in SSE4.1 registers, and the row passes of
//! contexts and residuals in eight 16-bit lanes, twice the lanes of the 32-bit
//! ones the compiler picks); x86-64-v3 (AVX2, BMI1/2, LZCNT: there the
//! compiler's eight 32-bit lanes do as well).

use super::bits::BitReader;
use super::pixels::Body;
use super::prediction::RowCtx;
use super::{encode_impl, EncScratch};
use crate::depth_codec::CodecError;

/// An x86-64 micro-architecture level the depth codecs' hot loops are
/// compiled for (ordered: each has the one before's features).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum CpuLevel {
    /// x86-64 as first defined (SSE2): what any x86-64 CPU runs, and every
    /// other architecture's build.
    Baseline,
    /// x86-64-v2: SSE3, SSSE3, SSE4.1/4.2, POPCNT (e.g. the rover's Apollo Lake).
    V2,
    /// x86-64-v3: v2 plus AVX2, BMI1/2, LZCNT.
    V3,
}

impl CpuLevel {
    /// Every level, lowest first.
    pub const ALL: [CpuLevel; 3] = [CpuLevel::Baseline, CpuLevel::V2, CpuLevel::V3];

    /// The level's short name: `baseline`, `v2` or `v3`.
    pub fn name(self) -> &'static str {
        match self {
            CpuLevel::Baseline => "baseline",
            CpuLevel::V2 => "v2",
            CpuLevel::V3 => "v3",
        }
    }

    /// The level named `name` (see [`CpuLevel::name`]).
    pub fn from_name(name: &str) -> Option<CpuLevel> {
        CpuLevel::ALL.into_iter().find(|l| l.name() == name)
    }
}

thread_local! {
    /// The highest level this thread's coders may use (what the CPU has caps it too).
    pub(in crate::depth_codec) static LEVEL_CAP: std::cell::Cell<CpuLevel> = const { std::cell::Cell::new(CpuLevel::V3) };
}

/// The level this thread's coders run: the CPU's best, under the thread's cap.
pub(in crate::depth_codec) fn cpu_level() -> CpuLevel {
    LEVEL_CAP.with(|c| c.get()).min(detected_level())
}

#[cfg(target_arch = "x86_64")]
fn detected_level() -> CpuLevel {
    use std::is_x86_feature_detected as has;
    if has!("avx2") && has!("bmi1") && has!("bmi2") && has!("lzcnt") && has!("popcnt") {
        CpuLevel::V3
    } else if has!("sse4.2") && has!("sse4.1") && has!("ssse3") && has!("sse3") && has!("popcnt") {
        CpuLevel::V2
    } else {
        CpuLevel::Baseline
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detected_level() -> CpuLevel {
    CpuLevel::Baseline
}

/// Appends the coded image to `out`.
pub(super) fn encode(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
    #[cfg(target_arch = "x86_64")]
    match cpu_level() {
        // SAFETY: the CPU has the features these are compiled for.
        CpuLevel::V3 => return unsafe { encode_v3(img, w, out, s) },
        CpuLevel::V2 => return unsafe { encode_v2(img, w, out, s) },
        CpuLevel::Baseline => {}
    }
    encode_impl::<false>(img, w, out, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
fn encode_v3(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
    encode_impl::<false>(img, w, out, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
fn encode_v2(img: &[u16], w: usize, out: &mut Vec<u8>, s: &mut EncScratch) {
    encode_impl::<true>(img, w, out, s)
}

impl Body<'_> {
    /// Decodes every valid pixel, reading the bit stream as `BITS` says ([`super::pixels::BITS_NONE`] …).
    pub(super) fn run<const BITS: u8>(
        &mut self,
        bits: &mut BitReader,
        row: &mut RowCtx,
    ) -> Result<(), CodecError> {
        #[cfg(target_arch = "x86_64")]
        match cpu_level() {
            // SAFETY: the CPU has the features these are compiled for.
            CpuLevel::V3 => return unsafe { self.run_v3::<BITS>(bits, row) },
            CpuLevel::V2 => return unsafe { self.run_v2::<BITS>(bits, row) },
            CpuLevel::Baseline => {}
        }
        self.run_impl::<BITS, false, false>(bits, row)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
    fn run_v3<const BITS: u8>(
        &mut self,
        bits: &mut BitReader,
        row: &mut RowCtx,
    ) -> Result<(), CodecError> {
        self.run_impl::<BITS, true, false>(bits, row)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
    fn run_v2<const BITS: u8>(
        &mut self,
        bits: &mut BitReader,
        row: &mut RowCtx,
    ) -> Result<(), CodecError> {
        self.run_impl::<BITS, true, true>(bits, row)
    }
}

#[cfg(test)]
pub(super) mod tests {
    use crate::camera::DepthImage;
    use crate::depth_codec::{synthetic_frame, DepthDecoder, DepthEncoder};
    use crate::messages::CodecId;

    use super::{CpuLevel, LEVEL_CAP};

    #[test]
    fn the_cap_lowers_the_level_and_never_raises_it() {
        let best = super::detected_level();
        for cap in CpuLevel::ALL {
            LEVEL_CAP.with(|c| c.set(cap));
            assert_eq!(super::cpu_level(), cap.min(best));
        }
        LEVEL_CAP.with(|c| c.set(CpuLevel::V3));
        assert_eq!(super::cpu_level(), best);
        for l in CpuLevel::ALL {
            assert_eq!(CpuLevel::from_name(l.name()), Some(l));
        }
        assert_eq!(CpuLevel::from_name("v4"), None);
    }

    #[test]
    fn every_level_codes_the_same_bytes_and_pixels() {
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
                for level in CpuLevel::ALL {
                    LEVEL_CAP.with(|c| c.set(level));
                    let mut out = Vec::new();
                    DepthEncoder::new().encode(codec, &img, &mut out).unwrap();
                    payloads.push(out);
                }
                for p in &payloads[1..] {
                    assert_eq!(&payloads[0], p, "{codec:?} {}x{}", img.width, img.height);
                }
                let mut decoded = Vec::new();
                for level in CpuLevel::ALL {
                    LEVEL_CAP.with(|c| c.set(level));
                    decoded.push(
                        DepthDecoder::new()
                            .decode(codec, &payloads[0], img.width, img.height)
                            .unwrap(),
                    );
                }
                LEVEL_CAP.with(|c| c.set(CpuLevel::V3));
                for d in &decoded[1..] {
                    assert_eq!(&decoded[0], d);
                }
                if codec == CodecId::DepthLossless {
                    assert_eq!(decoded[0], img.data);
                }
            }
        }
    }
}
