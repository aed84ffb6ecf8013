//! Decimation of depth images, with intrinsics scaled to keep the rays.

use crate::camera::{DepthImage, Intrinsics};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth_codec::synthetic_frame;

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
