//! Writes a synthetic D435-like 848×480 frame as a binary PCD, for
//! scripts/bench-pipeline.sh (the speed target's synthetic case):
//! `cargo bench -p ground-station --bench synth_frame -- OUT.pcd`.
//!
//! The depth image is ray-cast (camera 0.35 m above a floor, pitched 20° down,
//! boxes and a pole on the floor, a wall at 5 m), given depth noise growing
//! with z² as stereo depth does, quantised to 1 mm, limited to 0.1–4 m, and
//! deprojected with `protocol::camera::deproject`. Camera frame: x right,
//! y down, z forward. Fixed seed: the same file every run.

use protocol::camera::{deproject, DepthImage, Intrinsics, RangeLimits};
use protocol::pcd::{self, PointCloud};
use rand::{Rng, SeedableRng};

/// Axis-aligned box in the world frame (x forward, y left, z up).
struct Aabb {
    lo: [f32; 3],
    hi: [f32; 3],
}

fn ray_box(o: [f32; 3], d: [f32; 3], b: &Aabb) -> Option<f32> {
    let (mut t0, mut t1) = (0f32, f32::INFINITY);
    for k in 0..3 {
        let inv = 1.0 / d[k];
        let (mut a, mut c) = ((b.lo[k] - o[k]) * inv, (b.hi[k] - o[k]) * inv);
        if a > c {
            std::mem::swap(&mut a, &mut c);
        }
        t0 = t0.max(a);
        t1 = t1.min(c);
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

fn main() {
    let out = std::env::args().skip(1).find(|a| !a.starts_with("--")).unwrap_or_else(|| "synthetic_848x480.pcd".into());
    let intr = Intrinsics::d435_848x480();
    let (w, h) = (intr.width as usize, intr.height as usize);
    let cam_h = 0.35f32;
    let pitch = 20f32.to_radians();
    let boxes = [
        Aabb { lo: [1.2, -0.4, 0.0], hi: [1.5, -0.1, 0.3] },
        Aabb { lo: [2.0, 0.3, 0.0], hi: [2.4, 0.8, 0.5] },
        Aabb { lo: [3.0, -1.2, 0.0], hi: [3.1, -1.1, 1.2] },
        Aabb { lo: [0.8, 0.5, 0.0], hi: [0.95, 0.65, 0.15] },
        Aabb { lo: [5.0, -10.0, 0.0], hi: [5.2, 10.0, 3.0] },
    ];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(848);
    let unit = 0.001f32;
    let mut depth = vec![0u16; w * h];
    for v in 0..h {
        for u in 0..w {
            // Camera ray (x right, y down, z forward) → world (x fwd, y left, z up), pitched down.
            let (xc, yc) = ((u as f32 - intr.ppx) / intr.fx, (v as f32 - intr.ppy) / intr.fy);
            let (fwd, up) = (1.0f32, -yc);
            // Rotation about the world y axis by -pitch: forward tips down.
            let dir = [fwd * pitch.cos() + up * pitch.sin(), -xc, -fwd * pitch.sin() + up * pitch.cos()];
            let o = [0.0, 0.0, cam_h];
            let mut t = if dir[2] < 0.0 { -cam_h / dir[2] } else { f32::INFINITY };
            for b in &boxes {
                if let Some(tb) = ray_box(o, dir, b) {
                    t = t.min(tb);
                }
            }
            // Depth = distance along the optical axis; the ray has unit forward component.
            let z = t;
            if !z.is_finite() || rng.gen::<f32>() < 0.02 {
                continue; // no return, or a stereo dropout
            }
            let noisy = z + (rng.gen::<f32>() - 0.5) * 0.004 * z * z;
            let q = (noisy / unit).round();
            if q > 0.0 && q < u16::MAX as f32 {
                depth[v * w + u] = q as u16;
            }
        }
    }
    let img = DepthImage { width: w as u32, height: h as u32, depth_unit_m: unit, data: depth };
    let mut points = Vec::new();
    deproject(&img, &intr, RangeLimits { min_m: 0.1, max_m: 4.0 }, 1, &mut points).expect("deproject");
    let mut buf = Vec::new();
    pcd::write_pcd_binary(&PointCloud::unorganized(points.clone()), &mut buf);
    std::fs::write(&out, buf).unwrap_or_else(|e| panic!("writing {out}: {e}"));
    println!("wrote {out}: {} points", points.len());
}
