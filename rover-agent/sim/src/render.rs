//! The virtual D435: ray-cast depth in 1 mm units with D435-like artefacts,
//! and a ground-truth label per pixel.
//!
//! Rays are set up once per column and once per row (the world direction of
//! pixel (u, v) is `col[u] + row[v]`), the ground is intersected analytically
//! (or marched where the world has ramps/hills), and each obstacle is only
//! tested inside the screen rectangle of its bounding sphere, so the cost is
//! one plane test per pixel plus each obstacle's screen area.

use protocol::camera::{Extrinsics, Intrinsics};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use protocol::config::ConfigError;
use serde::{Deserialize, Serialize};

use super::world::{Prim, PrimKind, World};

/// Label of a pixel that hit nothing (sky, beyond range).
pub const LABEL_NONE: u16 = 0;
/// Label of a pixel on the ground's surface (plane, ramps, hills).
pub const LABEL_GROUND: u16 = 1;
/// Label of a pixel below the ground: inside a hole or past a drop-off.
pub const LABEL_DROP: u16 = 2;
/// Label of a pixel on a step (its top or its faces): ground where the rover
/// climbs it, an obstacle where it is higher than that.
pub const LABEL_STEP: u16 = 3;
/// Obstacle `i` of the world is labelled `LABEL_OBSTACLE0 + i`.
pub const LABEL_OBSTACLE0: u16 = 16;

/// D435-like depth artefacts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseParams {
    /// Off = perfect depth (still quantized to the depth unit).
    pub enabled: bool,
    /// Stereo baseline (m); the D435's is 50 mm.
    pub baseline_m: f32,
    /// Sub-pixel disparity error (px); σ_z = z²·subpixel/(fx·baseline).
    pub subpixel: f32,
    /// Chance that a pixel has no depth (texture-less spots).
    pub dropout: f32,
    /// Relative depth jump that counts as an edge.
    pub edge_jump: f32,
    /// At an edge, chance that the background-side pixel is invalid (else it becomes a flying pixel).
    pub edge_invalid: f32,
    /// Closer than this the D435 cannot match: 0 or a random far value.
    pub min_range_m: f32,
    /// Chance that a too-close pixel reads as a random far value rather than 0.
    pub near_garbage: f32,
    /// Farther than this reads as 0.
    pub max_range_m: f32,
}

impl Default for NoiseParams {
    fn default() -> Self {
        NoiseParams {
            enabled: true,
            baseline_m: 0.05,
            subpixel: 0.08,
            dropout: 0.005,
            edge_jump: 0.05,
            edge_invalid: 0.5,
            min_range_m: 0.1,
            near_garbage: 0.5,
            max_range_m: 10.0,
        }
    }
}

impl NoiseParams {
    /// Checks every value; keys are relative to the `noise` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let unit = |v: f32, w: &str| if (0.0..=1.0).contains(&v) { Ok(()) } else { Err(ConfigError::new(w, format!("must be in 0..1 (got {v})"))) };
        unit(self.dropout, "dropout")?;
        unit(self.edge_invalid, "edge_invalid")?;
        unit(self.near_garbage, "near_garbage")?;
        for (v, w) in [(self.baseline_m, "baseline_m"), (self.edge_jump, "edge_jump"), (self.max_range_m, "max_range_m")] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(w, format!("must be > 0 (got {v})")));
            }
        }
        if !(self.subpixel.is_finite() && self.subpixel >= 0.0 && self.min_range_m.is_finite() && self.min_range_m >= 0.0) {
            return Err(ConfigError::new("subpixel", format!("subpixel and min_range_m must be >= 0 (got {} and {})", self.subpixel, self.min_range_m)));
        }
        Ok(())
    }
}

/// The rover's pose in the world for one frame (the camera rides on it).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RoverPose {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    /// Height of the ground under the rover.
    pub z: f32,
    /// Body attitude from the ground under the wheels (rad, REP-103 like the
    /// extrinsics: positive pitch is nose down, positive roll is left side up).
    pub pitch: f32,
    pub roll: f32,
}

/// Ray caster for one camera; owns its buffers and its noise generator.
pub struct Renderer {
    intr: Intrinsics,
    extr: Extrinsics,
    noise: NoiseParams,
    rng: ChaCha8Rng,
    seed: u64,
    /// Normalized image coordinates per column and per row.
    xn: Vec<f32>,
    yn: Vec<f32>,
    col: Vec<[f32; 3]>,
    row: Vec<[f32; 3]>,
    t: Vec<f32>,
    pieces: Vec<(Prim, u16)>,
    col_l: Vec<[f32; 3]>,
}

/// Longest box piece the renderer tests as one (m).
const SEGMENT_M: f32 = 0.6;

fn split_long(prim: Prim, label: u16, out: &mut Vec<(Prim, u16)>) {
    let PrimKind::Box { hx, hy } = prim.kind else {
        out.push((prim, label));
        return;
    };
    let n = (2.0 * hx / SEGMENT_M).ceil().max(1.0) as usize;
    if n == 1 {
        out.push((prim, label));
        return;
    }
    let (s, c) = prim.yaw.sin_cos();
    let piece = hx / n as f32;
    for i in 0..n {
        let off = -hx + piece * (2 * i + 1) as f32;
        out.push((Prim { kind: PrimKind::Box { hx: piece, hy }, cx: prim.cx + c * off, cy: prim.cy + s * off, ..prim }, label));
    }
}

/// What one render produced (borrowed from the caller's buffers).
pub struct RenderTargets<'a> {
    /// Depth in `depth_unit_m` units, 0 = no data.
    pub depth: &'a mut Vec<u16>,
    /// Ground truth per pixel (LABEL_*).
    pub labels: &'a mut Vec<u16>,
}

impl Renderer {
    pub fn new(intr: Intrinsics, extr: Extrinsics, noise: NoiseParams, seed: u64) -> Self {
        let xn = (0..intr.width).map(|u| (u as f32 - intr.ppx) / intr.fx).collect();
        let yn = (0..intr.height).map(|v| (v as f32 - intr.ppy) / intr.fy).collect();
        Renderer {
            intr,
            extr,
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed),
            seed,
            xn,
            yn,
            col: vec![[0.0; 3]; intr.width as usize],
            row: vec![[0.0; 3]; intr.height as usize],
            t: vec![0.0; intr.pixels()],
            pieces: Vec::new(),
            col_l: Vec::new(),
        }
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intr
    }

    /// Renders the world seen from `pose`. `prims` are the obstacles at this
    /// instant (labelled by index); the world supplies ground and steps.
    ///
    /// The noise is drawn from a generator seeded with `(seed, step)`, so
    /// rendering the same step twice gives the same frame.
    pub fn render(
        &mut self,
        world: &World,
        prims: &[Prim],
        pose: RoverPose,
        step: u64,
        depth_unit_m: f32,
        out: RenderTargets<'_>,
    ) {
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let n = w * h;
        out.depth.clear();
        out.depth.resize(n, 0);
        out.labels.clear();
        out.labels.resize(n, LABEL_NONE);
        let labels = out.labels;
        // Camera pose in the world: R_wc = R_wr·R_cr, o = pose + R_wr·t_cr, with
        // the body's R_wr = Rz(yaw)·Ry(pitch)·Rx(roll) (the same composition as the mount's).
        let (r_cr, t_cr) = self.extr.camera_to_rover();
        let body = Extrinsics { x_m: 0.0, y_m: 0.0, height_m: 0.0, roll_rad: pose.roll, pitch_rad: pose.pitch, yaw_rad: pose.yaw };
        let r_wr = body.rotation();
        let mul = |a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]| {
            let mut m = [[0.0f32; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
                }
            }
            m
        };
        let r = mul(&r_wr, &r_cr);
        let lift = |i: usize| (0..3).map(|k| r_wr[i][k] * t_cr[k]).sum::<f32>();
        let o = [pose.x + lift(0), pose.y + lift(1), pose.z + lift(2)];
        for (u, c) in self.col.iter_mut().enumerate() {
            let x = self.xn[u];
            *c = [r[0][0] * x, r[1][0] * x, r[2][0] * x];
        }
        for (v, rw) in self.row.iter_mut().enumerate() {
            let y = self.yn[v];
            *rw = [r[0][1] * y + r[0][2], r[1][1] * y + r[1][2], r[2][1] * y + r[2][2]];
        }
        let t_max = self.noise.max_range_m * 1.5;
        let march = world.has_height_field();
        // Ground pass: every pixel.
        for v in 0..h {
            let rw = self.row[v];
            for u in 0..w {
                let c = self.col[u];
                let d = [c[0] + rw[0], c[1] + rw[1], c[2] + rw[2]];
                let i = v * w + u;
                let (t, l) = if march { ground_march(world, o, d, t_max) } else { ground_plane(world, o, d) };
                if t < t_max {
                    self.t[i] = t;
                    labels[i] = l;
                } else {
                    self.t[i] = f32::INFINITY;
                }
            }
        }
        // Obstacle pass: steps (ground) then obstacles, each inside its screen rectangle.
        let steps = world.ground.steps.iter().map(|s| {
            let prim = Prim {
                kind: PrimKind::Box { hx: (s.max[0] - s.min[0]) / 2.0, hy: (s.max[1] - s.min[1]) / 2.0 },
                cx: (s.min[0] + s.max[0]) / 2.0,
                cy: (s.min[1] + s.max[1]) / 2.0,
                yaw: 0.0,
                z0: -1.0, // extends below the ground so a step is a solid block
                height: s.height + 1.0,
            };
            (prim, LABEL_STEP)
        });
        let obstacles = prims.iter().enumerate().map(|(i, p)| (*p, LABEL_OBSTACLE0 + i as u16));
        // Long boxes (walls) are cut into pieces of at most SEGMENT_M: each
        // piece's bounding sphere is small, so most of a wall is culled or
        // tested only where it is on screen.
        self.pieces.clear();
        for (prim, label) in steps.chain(obstacles) {
            split_long(prim, label, &mut self.pieces);
        }
        for k in 0..self.pieces.len() {
            let (prim, label) = self.pieces[k];
            let Some((u0, u1, v0, v1)) = self.screen_rect(&prim, o, &r) else { continue };
            match prim.kind {
                PrimKind::Box { hx, hy } => {
                    // In the box's frame (rotated by -yaw): the per-column and per-row
                    // directions rotate once here, not once per pixel.
                    let (s, c) = prim.yaw.sin_cos();
                    let rot = |a: [f32; 3]| [c * a[0] + s * a[1], -s * a[0] + c * a[1], a[2]];
                    let ol = rot([o[0] - prim.cx, o[1] - prim.cy, 0.0]);
                    let ol = [ol[0], ol[1], o[2] - prim.z0];
                    self.col_l.clear();
                    self.col_l.extend(self.col[u0..u1].iter().map(|&a| rot(a)));
                    for v in v0..v1 {
                        let rw = rot(self.row[v]);
                        for (j, cl) in self.col_l.iter().enumerate() {
                            let d = [cl[0] + rw[0], cl[1] + rw[1], cl[2] + rw[2]];
                            let i = v * w + u0 + j;
                            if let Some(t) = box_hit(ol, d, hx, hy, prim.height, self.t[i]) {
                                self.t[i] = t;
                                labels[i] = label;
                            }
                        }
                    }
                }
                PrimKind::Cylinder { .. } => {
                    for v in v0..v1 {
                        let rw = self.row[v];
                        for u in u0..u1 {
                            let c = self.col[u];
                            let d = [c[0] + rw[0], c[1] + rw[1], c[2] + rw[2]];
                            let i = v * w + u;
                            if let Some(t) = intersect(&prim, o, d) {
                                if t < self.t[i] {
                                    self.t[i] = t;
                                    labels[i] = label;
                                }
                            }
                        }
                    }
                }
            }
        }
        self.finish(depth_unit_m, out.depth, labels);
    }

    /// Pixel rectangle `[u0, u1) × [v0, v1)` that holds the prim's bounding
    /// sphere; `None` when it is entirely behind the camera.
    fn screen_rect(&self, prim: &Prim, o: [f32; 3], r: &[[f32; 3]; 3]) -> Option<(usize, usize, usize, usize)> {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let rxy = prim.bounding_radius_xy();
        let hz = prim.height / 2.0;
        let rad = (rxy * rxy + hz * hz).sqrt();
        let c = [prim.cx - o[0], prim.cy - o[1], prim.z0 + hz - o[2]];
        // Into the camera frame: p_c = R_wcᵀ · (c - o).
        let p = [
            r[0][0] * c[0] + r[1][0] * c[1] + r[2][0] * c[2],
            r[0][1] * c[0] + r[1][1] * c[1] + r[2][1] * c[2],
            r[0][2] * c[0] + r[1][2] * c[1] + r[2][2] * c[2],
        ];
        if p[2] < -rad {
            return None;
        }
        let full = Some((0, w, 0, h));
        // Exact bounds of a sphere's projection along one image axis: tangents
        // from the camera to the circle of radius `rad` around (a, z).
        let bounds = |a: f32, f: f32, pp: f32, n: usize| -> Option<(usize, usize)> {
            let dist = (a * a + p[2] * p[2]).sqrt();
            if dist <= rad * 1.0001 {
                return None;
            }
            let centre = a.atan2(p[2]);
            let half = (rad / dist).asin();
            let (lo, hi) = (centre - half, centre + half);
            let lim = std::f32::consts::FRAC_PI_2 - 1e-3;
            if lo <= -lim || hi >= lim {
                return None;
            }
            let plo = (f * lo.tan() + pp).floor().max(0.0);
            let phi = (f * hi.tan() + pp).ceil() + 1.0;
            if phi <= 0.0 || plo >= n as f32 {
                return Some((0, 0));
            }
            Some((plo as usize, (phi as usize).min(n)))
        };
        let (Some((u0, u1)), Some((v0, v1))) =
            (bounds(p[0], self.intr.fx, self.intr.ppx, w), bounds(p[1], self.intr.fy, self.intr.ppy, h))
        else {
            return full;
        };
        Some((u0, u1, v0, v1))
    }

    /// Turns ray lengths into noisy, quantized depth.
    fn finish(&mut self, unit: f32, depth: &mut [u16], labels: &[u16]) {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        let nz = self.noise;
        let max_units = u16::MAX as f32;
        if !nz.enabled {
            for (d, &t) in depth.iter_mut().zip(&self.t) {
                *d = if t.is_finite() && t <= nz.max_range_m { (t / unit).round().min(max_units) as u16 } else { 0 };
            }
            return;
        }
        let k = nz.subpixel / (self.intr.fx * nz.baseline_m);
        let dropout = (nz.dropout * 65536.0) as u64;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let t = self.t[i];
                if !t.is_finite() || t > nz.max_range_m {
                    depth[i] = 0;
                    continue;
                }
                if t < nz.min_range_m {
                    depth[i] = if self.rng.gen::<f32>() < nz.near_garbage {
                        (self.rng.gen_range(3.0..nz.max_range_m) / unit).min(max_units) as u16
                    } else {
                        0
                    };
                    continue;
                }
                // One 64-bit draw per pixel: the lowest 16 bits decide a dropout, and
                // the four 16-bit parts summed (Irwin-Hall, scaled to unit variance)
                // give the Gaussian-like depth error without transcendental functions.
                let r = self.rng.next_u64();
                if r & 0xFFFF < dropout {
                    depth[i] = 0;
                    continue;
                }
                let sum = (r & 0xFFFF) + ((r >> 16) & 0xFFFF) + ((r >> 32) & 0xFFFF) + (r >> 48);
                let g = (sum as f32 / 65536.0 - 2.0) * 3f32.sqrt();
                let mut z = t + k * t * t * g;
                // Edge artefacts: the background side of a depth jump is either
                // invalid or a "flying pixel" between the two surfaces.
                if u + 1 < w && labels[i] != labels[i + 1] {
                    let tn = self.t[i + 1];
                    if tn.is_finite() && (t - tn) > nz.edge_jump * t {
                        if self.rng.gen::<f32>() < nz.edge_invalid {
                            depth[i] = 0;
                            continue;
                        }
                        z = 0.5 * (t + tn);
                    }
                }
                if u > 0 && labels[i] != labels[i - 1] {
                    let tp = self.t[i - 1];
                    if tp.is_finite() && (t - tp) > nz.edge_jump * t {
                        if self.rng.gen::<f32>() < nz.edge_invalid {
                            depth[i] = 0;
                            continue;
                        }
                        z = 0.5 * (t + tp);
                    }
                }
                depth[i] = (z / unit).round().clamp(0.0, max_units) as u16;
            }
        }
    }
}

/// Ray vs the flat ground with its holes: (t, label), t = ∞ for no hit.
fn ground_plane(world: &World, o: [f32; 3], d: [f32; 3]) -> (f32, u16) {
    if d[2] >= -1e-6 {
        return (f32::INFINITY, LABEL_NONE);
    }
    let t = -o[2] / d[2];
    if t <= 0.0 {
        return (f32::INFINITY, LABEL_NONE);
    }
    hole_or_ground(world, o, d, t)
}

/// Given a ground hit at `t`, follows the ray into a hole if the hit is inside one.
fn hole_or_ground(world: &World, o: [f32; 3], d: [f32; 3], t: f32) -> (f32, u16) {
    let (x, y) = (o[0] + t * d[0], o[1] + t * d[1]);
    let Some(hole) = world.hole_at(x, y) else { return (t, LABEL_GROUND) };
    // Inside the pit: the floor, or the far wall where the ray leaves the rectangle.
    let t_floor = if d[2] < 0.0 { (-hole.depth - o[2]) / d[2] } else { f32::INFINITY };
    let exit = |oa: f32, da: f32, lo: f32, hi: f32| {
        if da > 0.0 {
            (hi - oa) / da
        } else if da < 0.0 {
            (lo - oa) / da
        } else {
            f32::INFINITY
        }
    };
    let t_exit = exit(o[0], d[0], hole.min[0], hole.max[0]).min(exit(o[1], d[1], hole.min[1], hole.max[1]));
    (t_floor.min(t_exit), LABEL_DROP)
}

/// Ray vs ramps and hills by marching with a step that grows with distance, then bisecting.
fn ground_march(world: &World, o: [f32; 3], d: [f32; 3], t_max: f32) -> (f32, u16) {
    // The smooth ground differs from z = 0 only inside the hills' circles and
    // the ramps' rectangles: march only where the ray's ground track crosses
    // them; elsewhere the plane test is exact.
    // z = 0 outside the ramps and hills, hit from above or (a camera down a ramp, below z = 0) from below.
    let t_plane = if d[2].abs() > 1e-6 && -o[2] / d[2] > 0.0 { -o[2] / d[2] } else { f32::INFINITY };
    let mut spans: [(f32, f32); 16] = [(0.0, 0.0); 16];
    let mut n = 0;
    let mut add = |a: f32, b: f32| {
        if n < spans.len() && b > a && b > 0.0 {
            spans[n] = (a.max(0.0), b);
            n += 1;
        }
    };
    for h in &world.ground.hills {
        let (ox, oy) = (o[0] - h.x, o[1] - h.y);
        let a = d[0] * d[0] + d[1] * d[1];
        let b = ox * d[0] + oy * d[1];
        let c = ox * ox + oy * oy - h.radius * h.radius;
        if a > 1e-12 && b * b - a * c > 0.0 {
            let r = (b * b - a * c).sqrt();
            add((-b - r) / a, (-b + r) / a);
        } else if c <= 0.0 {
            add(0.0, t_max);
        }
    }
    for r in &world.ground.ramps {
        let x_end = r.plateau_end_x.unwrap_or(r.max[0]).max(r.max[0]);
        let slab = |oa: f32, da: f32, lo: f32, hi: f32| {
            if da.abs() < 1e-12 {
                if oa >= lo && oa <= hi { (f32::NEG_INFINITY, f32::INFINITY) } else { (f32::INFINITY, f32::NEG_INFINITY) }
            } else {
                let (t1, t2) = ((lo - oa) / da, (hi - oa) / da);
                (t1.min(t2), t1.max(t2))
            }
        };
        let (x0, x1) = slab(o[0], d[0], r.min[0], x_end);
        let (y0, y1) = slab(o[1], d[1], r.min[1], r.max[1]);
        add(x0.max(y0), x1.min(y1));
    }
    let spans = &mut spans[..n];
    spans.sort_by(|a, b| a.0.total_cmp(&b.0));
    let f = |t: f32| o[2] + t * d[2] - world.smooth_height(o[0] + t * d[0], o[1] + t * d[1]);
    let mut plane_covered = false;
    for &(a, b) in spans.iter() {
        if a >= t_max {
            break;
        }
        if a > t_plane && !plane_covered {
            return hole_or_ground(world, o, d, t_plane); // the flat ground comes first
        }
        if t_plane >= a && t_plane <= b {
            plane_covered = true;
        }
        // The march starts a little out: a camera standing on the surface is not a hit.
        if let Some(t) = march(&f, a.max(0.05), b.min(t_max)) {
            return hole_or_ground(world, o, d, t);
        }
    }
    if t_plane < t_max && !plane_covered {
        return hole_or_ground(world, o, d, t_plane);
    }
    (f32::INFINITY, LABEL_NONE)
}

/// First root of `f` (ray height above the ground) in `[a, b]`, by steps that
/// grow with distance and then bisection.
fn march(f: &impl Fn(f32) -> f32, a: f32, b: f32) -> Option<f32> {
    let mut t0 = a;
    if f(t0) <= 0.0 {
        return Some(t0); // entering the region below its surface: the face at its edge
    }
    while t0 < b {
        let t1 = (t0 + 0.02 + 0.02 * t0).min(b);
        if f(t1) <= 0.0 {
            let (mut lo, mut hi) = (t0, t1);
            for _ in 0..8 {
                let m = 0.5 * (lo + hi);
                if f(m) > 0.0 {
                    lo = m
                } else {
                    hi = m
                }
            }
            return Some(0.5 * (lo + hi));
        }
        t0 = t1;
    }
    None
}

/// Ray (box frame: origin `o`, direction `d`) vs the box `[-hx, hx]×[-hy, hy]×[0, h]`:
/// the entry distance if it is nearer than `best`. Side faces from the x/y
/// slabs, then the top face for rays coming from above.
#[inline]
fn box_hit(o: [f32; 3], d: [f32; 3], hx: f32, hy: f32, h: f32, best: f32) -> Option<f32> {
    let slab = |oa: f32, da: f32, ha: f32| -> (f32, f32) {
        if da.abs() < 1e-12 {
            if oa.abs() <= ha {
                (f32::NEG_INFINITY, f32::INFINITY)
            } else {
                (f32::INFINITY, f32::NEG_INFINITY)
            }
        } else {
            let inv = 1.0 / da;
            let (a, b) = ((-ha - oa) * inv, (ha - oa) * inv);
            if a < b {
                (a, b)
            } else {
                (b, a)
            }
        }
    };
    let (x0, x1) = slab(o[0], d[0], hx);
    let (y0, y1) = slab(o[1], d[1], hy);
    let tn = x0.max(y0);
    let tf = x1.min(y1);
    if tn > tf || tf <= 0.0 || tn >= best {
        return None;
    }
    let z = o[2] + tn * d[2];
    if tn > 0.0 && (0.0..=h).contains(&z) {
        return Some(tn);
    }
    if o[2] > h && d[2] < 0.0 {
        let tt = (h - o[2]) / d[2];
        if tt >= tn && tt <= tf && tt > 0.0 && tt < best {
            return Some(tt);
        }
    }
    None
}

/// Ray vs an upright box or cylinder: the entry distance, if the ray enters it.
fn intersect(p: &Prim, o: [f32; 3], d: [f32; 3]) -> Option<f32> {
    let (ox, oy, oz) = (o[0] - p.cx, o[1] - p.cy, o[2] - p.z0);
    match p.kind {
        PrimKind::Box { hx, hy } => {
            let (s, c) = p.yaw.sin_cos();
            // Into the box frame (rotate by -yaw).
            let lo = [c * ox + s * oy, -s * ox + c * oy, oz];
            let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
            let lim = [(-hx, hx), (-hy, hy), (0.0, p.height)];
            let mut tn = f32::NEG_INFINITY;
            let mut tf = f32::INFINITY;
            for a in 0..3 {
                if ld[a].abs() < 1e-9 {
                    if lo[a] < lim[a].0 || lo[a] > lim[a].1 {
                        return None;
                    }
                } else {
                    let inv = 1.0 / ld[a];
                    let (mut t1, mut t2) = ((lim[a].0 - lo[a]) * inv, (lim[a].1 - lo[a]) * inv);
                    if t1 > t2 {
                        std::mem::swap(&mut t1, &mut t2);
                    }
                    tn = tn.max(t1);
                    tf = tf.min(t2);
                }
            }
            (tn <= tf && tn > 0.0).then_some(tn)
        }
        PrimKind::Cylinder { r } => {
            let a = d[0] * d[0] + d[1] * d[1];
            let mut best = None;
            if a > 1e-12 {
                let b = ox * d[0] + oy * d[1];
                let cc = ox * ox + oy * oy - r * r;
                let disc = b * b - a * cc;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let z = oz + t * d[2];
                    if t > 0.0 && z >= 0.0 && z <= p.height {
                        best = Some(t);
                    }
                }
            }
            if best.is_none() && d[2] < 0.0 {
                // The top cap, seen from above.
                let t = (p.height - oz) / d[2];
                let (x, y) = (ox + t * d[0], oy + t * d[1]);
                if t > 0.0 && x * x + y * y <= r * r {
                    best = Some(t);
                }
            }
            best
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::World;
    use protocol::camera::{deproject, DepthImage, RangeLimits};

    fn world(obstacles: &str) -> World {
        let text = format!("name='t'\n[start]\nx=0\ny=0\n[goal]\nx=5\ny=0\n{obstacles}");
        World::from_toml(&text, "t").unwrap()
    }

    fn render(w: &World, noise: bool) -> (Intrinsics, Extrinsics, Vec<u16>, Vec<u16>) {
        let intr = Intrinsics::from_fov(424, 240, 87f32.to_radians(), 58f32.to_radians());
        let extr = Extrinsics::default();
        let mut r = Renderer::new(intr, extr, NoiseParams { enabled: noise, ..Default::default() }, 7);
        let mut prims = Vec::new();
        w.prims_at(0.0, &mut prims);
        let (mut d, mut l) = (Vec::new(), Vec::new());
        r.render(w, &prims, RoverPose::default(), 0, 0.001, RenderTargets { depth: &mut d, labels: &mut l });
        (intr, extr, d, l)
    }

    #[test]
    fn flat_ground_deprojects_to_zero_height() {
        let w = world("");
        let (intr, extr, d, l) = render(&w, false);
        assert!(l.iter().filter(|&&x| x == LABEL_GROUND).count() > d.len() / 3, "lower part of the image sees ground");
        let img = DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data: d };
        let mut pts = Vec::new();
        deproject(&img, &intr, RangeLimits { min_m: 0.1, max_m: 10.0 }, 1, &mut pts).unwrap();
        extr.to_rover_frame(&mut pts);
        assert!(!pts.is_empty());
        for p in &pts {
            assert!(p[2].abs() < 0.01, "ground point off the plane: {p:?}");
        }
    }

    #[test]
    fn hill_surface_is_where_the_height_field_says() {
        let w = World::bundled("hill").unwrap();
        let intr = Intrinsics::from_fov(212, 120, 87f32.to_radians(), 58f32.to_radians());
        let extr = Extrinsics::default();
        let mut r = Renderer::new(intr, extr, NoiseParams { enabled: false, ..Default::default() }, 1);
        let (mut d, mut l) = (Vec::new(), Vec::new());
        // Standing 1.5 m before the hill's centre, looking at it.
        let pose = RoverPose { x: 1.5, ..Default::default() };
        r.render(&w, &[], pose, 0, 0.001, RenderTargets { depth: &mut d, labels: &mut l });
        let img = DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data: d };
        let mut pts = Vec::new();
        deproject(&img, &intr, RangeLimits { min_m: 0.1, max_m: 10.0 }, 1, &mut pts).unwrap();
        extr.to_rover_frame(&mut pts);
        let mut on_hill = 0;
        for p in &pts {
            let (x, y) = (p[0] + pose.x, p[1]);
            let h = w.smooth_height(x, y);
            assert!((p[2] - h).abs() < 0.01, "point {p:?} is {:.3} m off the surface ({h:.3})", p[2] - h);
            on_hill += (h > 0.05) as usize;
        }
        assert!(on_hill > 500, "the hill is in view: {on_hill} points on it");
    }

    /// A rover pitched down a ramp (its camera below z = 0, or just at it) or up one, and rolled:
    /// every ground point it sees lies on the height field, in the world frame.
    #[test]
    fn a_tilted_rover_sees_the_ground_where_it_is() {
        let intr = Intrinsics::from_fov(212, 120, 87f32.to_radians(), 58f32.to_radians());
        let extr = Extrinsics::default();
        for (name, x, pitch_deg, roll_deg) in [("ramp_down_10", 2.8, 10.0f32, 0.0f32), ("ramp_down_10", 2.72, 10.0, 0.0), ("ramp_up_20", 2.0, -20.0, 0.0), ("bumps", 2.0, 4.0, -5.0)] {
            let w = World::bundled(name).unwrap();
            let mut r = Renderer::new(intr, extr, NoiseParams { enabled: false, ..Default::default() }, 1);
            let (mut d, mut l) = (Vec::new(), Vec::new());
            let pose = RoverPose { x, y: 0.0, yaw: 0.0, z: w.smooth_height(x, 0.0), pitch: pitch_deg.to_radians(), roll: roll_deg.to_radians() };
            r.render(&w, &[], pose, 0, 0.001, RenderTargets { depth: &mut d, labels: &mut l });
            let img = DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data: d };
            let mut pts = Vec::new();
            deproject(&img, &intr, RangeLimits { min_m: 0.1, max_m: 10.0 }, 1, &mut pts).unwrap();
            extr.to_rover_frame(&mut pts);
            assert!(pts.len() > intr.pixels() / 3, "{name}: only {} points", pts.len());
            let body = Extrinsics { x_m: 0.0, y_m: 0.0, height_m: 0.0, roll_rad: pose.roll, pitch_rad: pose.pitch, yaw_rad: 0.0 }.rotation();
            for p in &pts {
                let wp: Vec<f32> = (0..3).map(|i| (0..3).map(|k| body[i][k] * p[k]).sum::<f32>()).collect();
                let (gx, gy, gz) = (wp[0] + pose.x, wp[1] + pose.y, wp[2] + pose.z);
                let h = w.smooth_height(gx, gy);
                assert!((gz - h).abs() < 0.02, "{name}: point {p:?} is {:.3} m off the surface ({h:.3})", gz - h);
            }
        }
    }

    #[test]
    fn box_ahead_is_seen_at_its_distance_and_labelled() {
        let w = world("[[obstacles]]\nkind='box'\nx=2.0\ny=0\nsize=[0.4,0.4,0.6]\n");
        let (intr, extr, d, l) = render(&w, false);
        // The row whose ray is horizontal (the optical axis is pitched 10° down).
        let u = intr.width as usize / 2;
        let v = (intr.ppy - intr.fy * extr.pitch_rad.tan()).round() as usize;
        let i = v * intr.width as usize + u;
        assert_eq!(l[i], LABEL_OBSTACLE0);
        let z = d[i] as f32 * 0.001;
        let mut p = [[(u as f32 - intr.ppx) / intr.fx * z, (v as f32 - intr.ppy) / intr.fy * z, z]];
        extr.to_rover_frame(&mut p);
        assert!((p[0][0] - 1.8).abs() < 0.005, "{p:?}");
    }

    #[test]
    fn cylinder_and_hole_are_rendered() {
        let w = world(
            "[[obstacles]]\nkind='cylinder'\nx=1.5\ny=0.5\nradius=0.2\nheight=0.5\n[[ground.holes]]\nmin=[1.0,-2.0]\nmax=[3.0,-0.2]\ndepth=1.0\n",
        );
        let (_, _, _, l) = render(&w, false);
        assert!(l.contains(&LABEL_OBSTACLE0));
        assert!(l.contains(&LABEL_DROP));
    }

    #[test]
    fn noise_grows_with_distance_and_is_seeded() {
        let w = world("[[obstacles]]\nkind='wall'\nfrom=[3,-5]\nto=[3,5]\nheight=3\n");
        let (_, _, a, _) = render(&w, true);
        let (_, _, b, _) = render(&w, true);
        assert_eq!(a, b, "same seed, same frame");
        let (_, _, clean, _) = render(&w, false);
        let diffs: Vec<f32> =
            a.iter().zip(&clean).filter(|(x, y)| **x > 0 && **y > 0).map(|(x, y)| *x as f32 - *y as f32).collect();
        let rms = (diffs.iter().map(|d| d * d).sum::<f32>() / diffs.len() as f32).sqrt();
        assert!(rms > 2.0 && rms < 200.0, "noise rms {rms} mm");
        assert!(a.iter().filter(|&&x| x == 0).count() > clean.iter().filter(|&&x| x == 0).count(), "dropouts");
    }

    #[test]
    fn too_close_reads_zero_or_far() {
        let w = world("[[obstacles]]\nkind='wall'\nfrom=[0.15,-5]\nto=[0.15,5]\nheight=3\n");
        let (_, _, d, _) = render(&w, true);
        // The wall is ~5 cm in front of the camera: nothing may read as a plausible near depth.
        assert!(d.iter().all(|&x| x == 0 || x >= 3000), "near pixels must be invalid");
        assert!(d.contains(&0));
    }
}
