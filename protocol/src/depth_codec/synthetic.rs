//! The synthetic D435-like depth frame, for tests, benches and the agent's
//! synthetic source (feature `test-utils`; always built for this crate's tests).

use crate::camera::{DepthImage, Intrinsics};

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
