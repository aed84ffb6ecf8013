//! Footprint collision and clearance checks in the ground plane.

use super::world::{Hole, Prim, PrimKind};

/// A rectangle in the plane: centre, heading and half extents.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub cx: f32,
    pub cy: f32,
    pub yaw: f32,
    pub hx: f32,
    pub hy: f32,
}

impl Rect {
    /// Corners, counter-clockwise.
    pub fn corners(&self) -> [[f32; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let ax = [c * self.hx, s * self.hx];
        let ay = [-s * self.hy, c * self.hy];
        [
            [self.cx + ax[0] + ay[0], self.cy + ax[1] + ay[1]],
            [self.cx - ax[0] + ay[0], self.cy - ax[1] + ay[1]],
            [self.cx - ax[0] - ay[0], self.cy - ax[1] - ay[1]],
            [self.cx + ax[0] - ay[0], self.cy + ax[1] - ay[1]],
        ]
    }

    /// Distance from a point to the rectangle (0 inside).
    pub fn point_distance(&self, p: [f32; 2]) -> f32 {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (p[0] - self.cx, p[1] - self.cy);
        let lx = (c * dx + s * dy).abs() - self.hx;
        let ly = (-s * dx + c * dy).abs() - self.hy;
        (lx.max(0.0).powi(2) + ly.max(0.0).powi(2)).sqrt()
    }
}

fn seg_point_distance(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
    ((a[0] + t * dx - p[0]).powi(2) + (a[1] + t * dy - p[1]).powi(2)).sqrt()
}

/// Whether two rectangles overlap (separating-axis test).
fn rects_overlap(a: &Rect, b: &Rect) -> bool {
    let ca = a.corners();
    let cb = b.corners();
    for r in [a, b] {
        let (s, c) = r.yaw.sin_cos();
        for axis in [[c, s], [-s, c]] {
            let proj = |pts: &[[f32; 2]; 4]| {
                let mut lo = f32::INFINITY;
                let mut hi = f32::NEG_INFINITY;
                for p in pts {
                    let d = p[0] * axis[0] + p[1] * axis[1];
                    lo = lo.min(d);
                    hi = hi.max(d);
                }
                (lo, hi)
            };
            let (a0, a1) = proj(&ca);
            let (b0, b1) = proj(&cb);
            if a1 < b0 || b1 < a0 {
                return false;
            }
        }
    }
    true
}

/// Distance between two rectangles (0 when they overlap).
pub fn rect_distance(a: &Rect, b: &Rect) -> f32 {
    if rects_overlap(a, b) {
        return 0.0;
    }
    let ca = a.corners();
    let cb = b.corners();
    let mut d = f32::INFINITY;
    for i in 0..4 {
        let (a0, a1) = (ca[i], ca[(i + 1) % 4]);
        let (b0, b1) = (cb[i], cb[(i + 1) % 4]);
        for j in 0..4 {
            d = d.min(seg_point_distance(a0, a1, cb[j]));
            d = d.min(seg_point_distance(b0, b1, ca[j]));
        }
    }
    d
}

/// Distance from the footprint to an obstacle (0 when touching or overlapping).
pub fn prim_distance(footprint: &Rect, prim: &Prim) -> f32 {
    match prim.kind {
        PrimKind::Box { hx, hy } => rect_distance(footprint, &Rect { cx: prim.cx, cy: prim.cy, yaw: prim.yaw, hx, hy }),
        PrimKind::Cylinder { r } => (footprint.point_distance([prim.cx, prim.cy]) - r).max(0.0),
    }
}

/// Distance from the footprint to the edge of a hole (0 when any part is over it).
pub fn hole_distance(footprint: &Rect, hole: &Hole) -> f32 {
    let h = Rect {
        cx: (hole.min[0] + hole.max[0]) / 2.0,
        cy: (hole.min[1] + hole.max[1]) / 2.0,
        yaw: 0.0,
        hx: (hole.max[0] - hole.min[0]) / 2.0,
        hy: (hole.max[1] - hole.min[1]) / 2.0,
    };
    rect_distance(footprint, &h)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fp(x: f32, y: f32, yaw: f32) -> Rect {
        Rect { cx: x, cy: y, yaw, hx: 0.2, hy: 0.2 }
    }

    #[test]
    fn box_distance_and_overlap() {
        let b = Prim { kind: PrimKind::Box { hx: 0.5, hy: 0.5 }, cx: 2.0, cy: 0.0, yaw: 0.0, z0: 0.0, height: 1.0 };
        assert!((prim_distance(&fp(0.0, 0.0, 0.0), &b) - 1.3).abs() < 1e-5);
        assert_eq!(prim_distance(&fp(1.4, 0.0, 0.0), &b), 0.0);
        // Rotated 45°, the footprint's corner reaches 0.2√2 ≈ 0.283 forward.
        let d = prim_distance(&fp(1.0, 0.0, std::f32::consts::FRAC_PI_4), &b);
        assert!((d - (0.5 - 0.2 * 2f32.sqrt())).abs() < 1e-4, "{d}");
    }

    #[test]
    fn cylinder_distance() {
        let c = Prim { kind: PrimKind::Cylinder { r: 0.1 }, cx: 0.0, cy: 1.0, yaw: 0.0, z0: 0.0, height: 1.0 };
        assert!((prim_distance(&fp(0.0, 0.0, 0.0), &c) - 0.7).abs() < 1e-5);
        assert_eq!(prim_distance(&fp(0.0, 0.75, 0.0), &c), 0.0);
    }

    #[test]
    fn hole_edge_distance() {
        let h = Hole { min: [1.0, -5.0], max: [3.0, 5.0], depth: 1.0 };
        assert!((hole_distance(&fp(0.0, 0.0, 0.0), &h) - 0.8).abs() < 1e-5);
        assert_eq!(hole_distance(&fp(0.9, 0.0, 0.0), &h), 0.0);
    }
}
