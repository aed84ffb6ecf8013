//! The sensor-precision codec ([`CodecId::DepthSensorPrecision`]): its error
//! bound and its quantizer.
//!
//! Lossy, with a stated bound far below the D435's own noise: every decoded
//! depth satisfies `|decoded − original| ≤ max(1 mm, 0.1 % · z² / m)` (see
//! [`sensor_precision_bound_m`]). Depth is quantized in a companded domain
//! (the step grows with z², like the sensor's error; levels adapted to the
//! values present) and goes through the lossless coder, whose histogram
//! packing codes level indices. Holes stay holes, valid stays valid. The
//! payload (version, depth unit, lossless body) is written and read by the
//! dispatch in the parent module.
//!
//! [`CodecId::DepthSensorPrecision`]: crate::messages::CodecId::DepthSensorPrecision

/// The sensor-precision error bound at depth `z_m` (metres): `max(1 mm, 0.001 · z²)`.
///
/// The D435's RMS depth error is about 2 % of z at 2 m (≈ 0.5 %·z²/m over
/// its range, per Intel's datasheet), so this bound sits well below it.
pub fn sensor_precision_bound_m(z_m: f64) -> f64 {
    (0.001 * z_m * z_m).max(0.001)
}

/// The sensor-precision quantizer of one image, as the levels its values go
/// to: `levels` (ascending, each used) and, per raw value present, `index` =
/// 1 + the position of its level (0 for a hole), in buffers reused between frames.
///
/// Greedy interval cover of the values present in `data` (smallest first):
/// the lowest uncovered value `x0` gets the level `r`, the largest present
/// value ≤ `x0 + b(x0)`, which then serves every value up to `r + b(x0)`, where
/// `b` is the bound in depth units (rounded down). The bound grows with depth, so
/// every value served is within its own bound; levels are values the camera
/// produced, so depth lattices (stereo disparity steps) survive.
#[derive(Default)]
pub(super) struct Quantizer {
    present: Vec<bool>,
    /// Raw value → 1 + the position of its level in `levels` (0: a hole).
    pub(super) index: Vec<u16>,
    /// The image's levels, ascending.
    pub(super) levels: Vec<u16>,
}

impl Quantizer {
    /// Fills `index` and `levels` for `data` at `unit_m` metres a unit.
    pub(super) fn quantize(&mut self, data: &[u16], unit_m: f32) {
        let Quantizer { present, index, levels } = self;
        let unit = unit_m as f64;
        present.clear();
        present.resize(1 << 16, false);
        for &v in data {
            present[v as usize] = true;
        }
        index.resize(1 << 16, 0);
        index[0] = 0;
        levels.clear();
        // The 1 mm floor (the bound at z = 0) in units, with a relative slack: the
        // unit arrives as an f32, up to 6e-8 off (0.001f32 is 1.00000005 mm), and
        // without it the floor became 0 units (lossless) below 1 m at 1 mm units.
        let floor = (sensor_precision_bound_m(0.0) / unit * (1.0 + 1e-7)).floor();
        let bound = |x: u32| -> u32 {
            // The z² part: the tiny slack keeps a bound of exactly n units from
            // flooring to n − 1 through floating-point error.
            let z2 = (sensor_precision_bound_m(x as f64 * unit) / unit + 1e-9).floor();
            floor.max(z2).min(65535.0) as u32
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
            levels.push(r as u16);
            index[x as usize..=end as usize].fill(levels.len() as u16);
            x = end + 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth_codec::tests::frames;
    use crate::depth_codec::{decode, encode, synthetic_frame};
    use crate::messages::CodecId;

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

    /// The 1 mm floor is one unit at 1 mm units (and ten at 0.1 mm), though
    /// the unit arrives as an f32 a little above 1 mm: every depth from 0.3 to
    /// 0.99 m goes to a level at most one floor away, more than two floors' worth of values a level.
    #[test]
    fn the_millimetre_floor_survives_the_f32_unit() {
        for (unit, step) in [(0.001f32, 1u32), (0.0001, 10)] {
            let lo = (0.3 / unit as f64).round() as u32;
            let hi = (0.99 / unit as f64).round() as u32;
            let data: Vec<u16> = (lo..=hi).map(|v| v as u16).collect();
            let mut quantizer = Quantizer::default();
            quantizer.quantize(&data, unit);
            let (index, table) = (&quantizer.index, &quantizer.levels);
            let q = |v: u16| table[index[v as usize] as usize - 1];
            assert!(table.windows(2).all(|w| w[0] < w[1]), "levels ascend");
            let mut levels: Vec<u16> = data.iter().map(|&v| q(v)).collect();
            assert!(data.iter().all(|&v| (q(v) as i32 - v as i32).unsigned_abs() <= step), "unit {unit}");
            levels.dedup();
            assert_eq!(&levels, table, "every level is used");
            let per_level = data.len() as f64 / levels.len() as f64;
            assert!(per_level > 2.0 * step as f64, "unit {unit}: {} values on {} levels", data.len(), levels.len());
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
}
