//! The local map and the route on it: cells of the odometry frame that held
//! obstacle or hazard points, kept while the rover drives on (cleared when
//! the camera looks at a cell again and sees nothing there), and a shortest
//! path to the goal round them (Dijkstra on an 8-connected grid, obstacles
//! grown by the footprint's half width plus the margin; cells never seen
//! count as free).
//!
//! The route only chooses the bearing the reactive layer aims for; the
//! clearance checks of every sector still decide what is driven. Without it a
//! reactive planner aims straight at the goal and stops at the first kerb or
//! ditch across the way, though the way round its end is in plain view.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

use protocol::messages::Pose2D;

/// What a cell of the map held.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Cell {
    /// Distance the rover had travelled when the cell was last seen occupied (m).
    travelled: f32,
    kind: Kind,
}

/// What was seen in a cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Kind {
    /// Ground that should have been seen but was not (a ledge, or just a crest):
    /// the route avoids it where it can, and crosses it where the only other way
    /// is far round (the reactive check decides, close up).
    Unseen,
    /// Ground seen below where it should be.
    Hazard,
    Obstacle,
}

/// Extra route cost of a step into a cell near unseen ground (in cells).
const UNSEEN_COST: f32 = 1.5;

/// Where the camera sees: a cone from `camera` (rover frame) of half-angle
/// `half_fov_rad`, from `near_m` out to `obstacle_m` (obstacles) or `hazard_m`
/// (hazards; 0: looking never clears them).
#[derive(Debug, Clone, Copy)]
pub(super) struct View {
    pub camera: [f32; 2],
    pub half_fov_rad: f32,
    pub near_m: f32,
    pub obstacle_m: f32,
    pub hazard_m: f32,
}

/// Cells of `CELL_M` in the odometry frame.
#[derive(Debug, Clone, Default)]
pub(super) struct LocalMap {
    cells: HashMap<(i32, i32), Cell>,
    // Route scratch, reused.
    cost: Vec<f32>,
    blocked: Vec<bool>,
    penalty: Vec<f32>,
    from: Vec<u32>,
}

const CELL_M: f32 = 0.1;
/// The route is sought within this of the rover (m).
const WINDOW_M: f32 = 5.0;
/// The route's bearing is taken to its point this far along (m).
const AIM_M: f32 = 1.0;

#[derive(PartialEq)]
struct Open(f32, u32);
impl Eq for Open {}
impl PartialOrd for Open {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Open {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1)) // min-heap on cost
    }
}

fn cell_of(x: f32, y: f32) -> (i32, i32) {
    ((x / CELL_M).floor() as i32, (y / CELL_M).floor() as i32)
}

/// The centre of a cell (odometry frame).
fn cell_centre(k: (i32, i32)) -> [f32; 2] {
    [(k.0 as f32 + 0.5) * CELL_M, (k.1 as f32 + 0.5) * CELL_M]
}

impl LocalMap {
    pub fn clear(&mut self) {
        self.cells.clear();
    }

    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Takes in one frame: `points` (rover frame x, y) seen at `pose`. Obstacle
    /// cells in view without a point now are cleared, and hazard and unseen
    /// cells where `saw_ground` (rover frame x, y) says the frame saw ground;
    /// cells not seen since the rover drove `forget_m` are forgotten.
    pub fn update(&mut self, pose: Pose2D, travelled: f32, points: &[([f32; 2], Kind)], view: &View, forget_m: f32, saw_ground: impl Fn(f32, f32) -> bool) {
        let body = pose.frame();
        let mut now: HashMap<(i32, i32), Kind> = HashMap::with_capacity(points.len() / 4);
        for (q, kind) in points {
            let [ox, oy] = body.to_odom(*q);
            let e = now.entry(cell_of(ox, oy)).or_insert(*kind);
            *e = (*e).max(*kind); // an obstacle outranks a hazard, which outranks unseen ground
        }
        self.cells.retain(|k, cell| {
            if travelled - cell.travelled > forget_m {
                return false;
            }
            if now.contains_key(k) {
                return true;
            }
            let [bx, by] = body.to_body(cell_centre(*k));
            let (x, y) = (bx - view.camera[0], by - view.camera[1]);
            let (r, bearing) = (x.hypot(y), y.atan2(x));
            if cell.kind != Kind::Obstacle && saw_ground(x + view.camera[0], y + view.camera[1]) {
                return false;
            }
            let reach = match cell.kind {
                Kind::Obstacle => view.obstacle_m,
                Kind::Hazard => view.hazard_m,
                Kind::Unseen => 0.0, // the ground check reports only the first gap on each line
            };
            // In view and empty now: whatever was there is gone.
            !(bearing.abs() < view.half_fov_rad && r > view.near_m && r < reach)
        });
        for (k, kind) in now {
            let e = self.cells.entry(k).or_insert(Cell { travelled, kind });
            *e = Cell { travelled, kind: kind.max(e.kind) };
        }
    }

    /// Forgets the obstacle cells whose centre (odometry frame) `inside` holds.
    pub fn forget_obstacles_where(&mut self, inside: impl Fn([f32; 2]) -> bool) {
        self.cells.retain(|k, cell| cell.kind != Kind::Obstacle || !inside(cell_centre(*k)));
    }

    /// Distance behind the rover's centre (m) to the nearest obstacle or
    /// hazard cell within `half_width` of its axis (`WINDOW_M` if none).
    pub fn room_behind(&self, pose: Pose2D, half_width: f32) -> f32 {
        let body = pose.frame();
        let reach = half_width + CELL_M / 2.0;
        self.cells
            .iter()
            .filter(|(_, cell)| cell.kind != Kind::Unseen)
            .filter_map(|(k, _)| {
                let [x, y] = body.to_body(cell_centre(*k));
                (x < 0.0 && y.abs() <= reach).then_some(-x - CELL_M / 2.0)
            })
            .fold(WINDOW_M, f32::min)
    }

    /// The bearing (rover frame, rad) of the route to `goal` (odometry frame),
    /// `AIM_M` along it; `None` when no route is left within the window.
    pub fn route_bearing(&mut self, pose: Pose2D, goal: [f32; 2], inflate_m: f32) -> Option<f32> {
        let n = (2.0 * WINDOW_M / CELL_M) as i32;
        let origin = cell_of(pose.x_m - WINDOW_M, pose.y_m - WINDOW_M);
        let size = (n * n) as usize;
        let idx = |c: (i32, i32)| -> Option<u32> {
            let (i, j) = (c.0 - origin.0, c.1 - origin.1);
            (i >= 0 && j >= 0 && i < n && j < n).then(|| (i * n + j) as u32)
        };
        self.blocked.clear();
        self.blocked.resize(size, false);
        self.penalty.clear();
        self.penalty.resize(size, 0.0);
        let r = (inflate_m / CELL_M).ceil() as i32;
        for (k, cell) in &self.cells {
            for di in -r..=r {
                for dj in -r..=r {
                    // Grown by a disc: a cell is blocked if any point of it is within inflate_m.
                    let d = ((di.abs() - 1).max(0) as f32).hypot((dj.abs() - 1).max(0) as f32) * CELL_M;
                    if d < inflate_m {
                        if let Some(i) = idx((k.0 + di, k.1 + dj)) {
                            match cell.kind {
                                Kind::Unseen => self.penalty[i as usize] = UNSEEN_COST,
                                _ => self.blocked[i as usize] = true,
                            }
                        }
                    }
                }
            }
        }
        let start = idx(cell_of(pose.x_m, pose.y_m))?;
        // A goal beyond the window is aimed at through the window's edge, towards it.
        let (gx, gy) = (goal[0] - pose.x_m, goal[1] - pose.y_m);
        let gd = gx.hypot(gy);
        let k = if gd > WINDOW_M - CELL_M { (WINDOW_M - CELL_M) / gd } else { 1.0 };
        let target = idx(cell_of(pose.x_m + gx * k, pose.y_m + gy * k))?;
        if self.blocked[target as usize] {
            return None;
        }
        self.blocked[start as usize] = false; // the rover stands where it stands
        self.cost.clear();
        self.cost.resize(size, f32::INFINITY);
        self.from.clear();
        self.from.resize(size, u32::MAX);
        let mut open = BinaryHeap::new();
        self.cost[start as usize] = 0.0;
        open.push(Open(0.0, start));
        let steps = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0), (1, 1, 1.414_213_5), (1, -1, 1.414_213_5), (-1, 1, 1.414_213_5), (-1, -1, 1.414_213_5)];
        while let Some(Open(c, u)) = open.pop() {
            if u == target {
                break;
            }
            if c > self.cost[u as usize] {
                continue;
            }
            let (ui, uj) = ((u as i32) / n, (u as i32) % n);
            for (di, dj, w) in steps {
                let (vi, vj) = (ui + di, uj + dj);
                if vi < 0 || vj < 0 || vi >= n || vj >= n {
                    continue;
                }
                let v = (vi * n + vj) as usize;
                if self.blocked[v] {
                    continue;
                }
                let nc = c + w * (1.0 + self.penalty[v]);
                if nc < self.cost[v] {
                    self.cost[v] = nc;
                    self.from[v] = u;
                    open.push(Open(nc, v as u32));
                }
            }
        }
        if !self.cost[target as usize].is_finite() {
            return None;
        }
        // Walk back from the target; aim at the path's point AIM_M from the start.
        let mut path = vec![target];
        while let Some(&u) = path.last() {
            let f = self.from[u as usize];
            if f == u32::MAX {
                break;
            }
            path.push(f);
        }
        path.reverse();
        let centre = |u: u32| [((u as i32 / n + origin.0) as f32 + 0.5) * CELL_M, ((u as i32 % n + origin.1) as f32 + 0.5) * CELL_M];
        let aim = path
            .iter()
            .map(|&u| centre(u))
            .find(|q| (q[0] - pose.x_m).hypot(q[1] - pose.y_m) >= AIM_M)
            .unwrap_or_else(|| if gd < WINDOW_M { goal } else { centre(target) });
        let [x, y] = pose.to_body(aim);
        Some(y.atan2(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view() -> View {
        View { camera: [0.1, 0.0], half_fov_rad: 38f32.to_radians(), near_m: 0.4, obstacle_m: 3.0, hazard_m: 1.2 }
    }

    /// A wall across the way from y = -3 to 0.9 at x = 2: the route goes round its left end.
    #[test]
    fn routes_round_the_end_of_a_wall_and_none_when_closed() {
        let mut m = LocalMap::default();
        let wall: Vec<([f32; 2], Kind)> = (0..40).map(|i| ([2.0, -3.0 + i as f32 * 0.1], Kind::Obstacle)).collect();
        let pose = Pose2D::default();
        m.update(pose, 0.0, &wall, &view(), 5.0, |_, _| false);
        let b = m.route_bearing(pose, [5.0, 0.0], 0.3).unwrap();
        assert!(b > 10f32.to_radians(), "aims left of the wall's end: {}", b.to_degrees());
        // Closed all round: no route.
        let mut m = LocalMap::default();
        let mut box_pts: Vec<([f32; 2], Kind)> = Vec::new();
        for i in 0..=40 {
            let t = -2.0 + i as f32 * 0.1;
            box_pts.extend([([2.0, t], Kind::Obstacle), ([-2.0, t], Kind::Hazard), ([t, 2.0], Kind::Obstacle), ([t, -2.0], Kind::Obstacle)]);
        }
        m.update(pose, 0.0, &box_pts, &View { half_fov_rad: 3.2, ..view() }, 5.0, |_, _| false);
        assert_eq!(m.route_bearing(pose, [5.0, 0.0], 0.3), None);
    }

    /// Unseen ground across the whole way is crossed (a ramp's crest); a patch of it
    /// with an easy way round is avoided (a ledge beside the way).
    #[test]
    fn unseen_ground_is_avoided_only_where_the_way_round_is_short() {
        let pose = Pose2D::default();
        let mut m = LocalMap::default();
        let band: Vec<([f32; 2], Kind)> = (0..200).map(|i| ([1.5, -10.0 + i as f32 * 0.1], Kind::Unseen)).collect();
        m.update(pose, 0.0, &band, &view(), 5.0, |_, _| false);
        let b = m.route_bearing(pose, [4.0, 0.0], 0.3).unwrap();
        assert!(b.abs() < 5f32.to_radians(), "straight over the crest: {}", b.to_degrees());
        let mut m = LocalMap::default();
        let patch: Vec<([f32; 2], Kind)> = (0..15).map(|i| ([1.5, -0.7 + i as f32 * 0.1], Kind::Unseen)).collect();
        m.update(pose, 0.0, &patch, &view(), 5.0, |_, _| false);
        let b = m.route_bearing(pose, [4.0, 0.0], 0.3).unwrap();
        assert!(b.abs() > 10f32.to_radians(), "round the patch: {}", b.to_degrees());
    }

    #[test]
    fn cells_in_view_and_empty_are_cleared_and_old_ones_forgotten() {
        let mut m = LocalMap::default();
        let pose = Pose2D::default();
        m.update(pose, 0.0, &[([1.5, 0.0], Kind::Obstacle), ([-1.0, 0.0], Kind::Obstacle), ([1.0, 0.1], Kind::Hazard)], &view(), 5.0, |_, _| false);
        assert_eq!(m.len(), 3);
        // Next frame sees nothing: the cells ahead go (the hazard is within the ground check's reach); behind stays.
        m.update(pose, 0.0, &[], &view(), 5.0, |_, _| false);
        assert_eq!(m.len(), 1);
        m.update(pose, 6.0, &[], &view(), 5.0, |_, _| false);
        assert_eq!(m.len(), 0, "forgotten after 5 m");
        // A hazard is cleared where ground is seen again, not merely by looking.
        m.update(pose, 6.0, &[([2.0, 0.0], Kind::Hazard)], &View { hazard_m: 0.0, ..view() }, 5.0, |_, _| false);
        m.update(pose, 6.0, &[], &View { hazard_m: 0.0, ..view() }, 5.0, |_, _| false);
        assert_eq!(m.len(), 1);
        m.update(pose, 6.0, &[], &View { hazard_m: 0.0, ..view() }, 5.0, |x, _| x > 1.9 && x < 2.2);
        assert_eq!(m.len(), 0);
    }
}
