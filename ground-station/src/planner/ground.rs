//! The ground: heights above it (the zones, or the fitted plane when it is
//! plausibly the ground under the rover) and the ground-ahead check, per
//! sector, on a grid.

use super::{PlanInput, Planner};
use crate::pipeline::GroundSurface;

/// Ground-check grid geometry.
struct Grid {
    x0: f32,
    y0: f32,
    cell: f32,
    nx: usize,
    ny: usize,
}

impl Grid {
    fn index(&self, x: f32, y: f32) -> Option<usize> {
        let i = ((x - self.x0) / self.cell).floor();
        let j = ((y - self.y0) / self.cell).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny).then(|| i as usize * self.ny + j as usize)
    }
}

/// Height of a point above the ground, as the planner measures it. A single
/// fitted plane is used only if it is plausibly the ground under the rover
/// (level and within `max_plane_offset_m` of z = 0, where the mount puts it):
/// RANSAC can prefer a larger surface, such as the floor below a drop-off.
pub fn height_above_ground(ground: &GroundSurface, q: &[f32; 3], max_plane_offset_m: f32) -> f32 {
    match ground {
        GroundSurface::Plane(pl) if pl[2].abs() > 0.95 && pl[3].abs() < max_plane_offset_m => ground.height(q),
        GroundSurface::Zones(_) => ground.height(q),
        _ => q[2],
    }
}

impl Planner {
    fn ground_grid(&self) -> Grid {
        let g = self.params.ground;
        let reach = g.far_m + self.params.half_width();
        Grid { x0: 0.0, y0: -reach, cell: g.cell_m, nx: (reach / g.cell_m).ceil() as usize + 1, ny: (2.0 * reach / g.cell_m).ceil() as usize + 1 }
    }

    /// Whether this frame saw ground at (x, y) (rover frame; after `ground_clearance`).
    pub(super) fn saw_ground(&self, x: f32, y: f32) -> bool {
        self.ground_grid().index(x, y).is_some_and(|i| self.grid.get(i).is_some_and(|&n| n >= self.params.ground.min_points_per_cell))
    }

    pub(super) fn height(&self, q: &[f32; 3], ground: &GroundSurface) -> f32 {
        height_above_ground(ground, q, self.params.ground.max_plane_offset_m)
    }

    fn is_ground(&self, q: &[f32; 3], ground: &GroundSurface) -> bool {
        match ground {
            GroundSurface::Zones(z) => z.is_ground(q),
            _ => self.height(q, ground).abs() <= self.params.ground.tolerance_m,
        }
    }

    /// Per sector: distance the footprint's front travels before reaching
    /// ground the camera should see but does not.
    pub(super) fn ground_clearance(&mut self, sectors: &[f32], input: &PlanInput<'_>) -> Vec<f32> {
        let p = self.params;
        let g = p.ground;
        let hw = p.half_width();
        let grid = self.ground_grid();
        self.grid.clear();
        self.grid.resize(grid.nx * grid.ny, 0);
        for q in input.cloud {
            if self.is_ground(q, input.ground) {
                if let Some(i) = grid.index(q[0], q[1]) {
                    self.grid[i] += 1;
                }
            }
        }
        let fov = g.fov_half_deg.to_radians();
        let front = p.footprint_length_m / 2.0;
        self.hazards.clear();
        let mut out = Vec::with_capacity(sectors.len());
        for (k, &th) in sectors.iter().enumerate() {
            let (s, c) = th.sin_cos();
            let mut d = f32::INFINITY;
            let mut along = g.near_m;
            // The check reaches `far_m` ahead (not along the heading): a heading at an
            // angle to an edge across the way must not look clearer for seeing less of it.
            'walk: while along * c <= g.far_m {
                if along - front > self.clear[k] {
                    break; // behind the obstacle that blocks this sector: occluded, not missing
                }
                for lat in [-hw, 0.0, hw] {
                    let x = along * c - lat * s;
                    let y = along * s + lat * c;
                    let bearing = (y - g.camera_xy_m[1]).atan2(x - g.camera_xy_m[0]);
                    if bearing.abs() > fov || x < g.near_m {
                        continue; // not in view: no evidence either way
                    }
                    let seen = grid.index(x, y).is_some_and(|i| self.grid[i] >= g.min_points_per_cell);
                    if !seen {
                        // Missing at the near edge of the view: the gap may start anywhere in the blind zone.
                        d = if along <= g.near_m + 1e-4 { 0.0 } else { along - front - g.cell_m };
                        // Remembered as a hazard (points across the cell's near edge), so the
                        // gap is still avoided once it leaves the view.
                        let back = g.cell_m / 2.0;
                        for k in [-1.0f32, 0.0, 1.0] {
                            let off = k * back;
                            self.hazards.push([x - back * c - off * s, y - back * s + off * c]);
                        }
                        break 'walk;
                    }
                }
                along += g.cell_m;
            }
            out.push(d);
        }
        out
    }
}
