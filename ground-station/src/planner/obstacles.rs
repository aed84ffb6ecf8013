//! The obstacle points a frame plans with (the height band, remembered points
//! out of the camera's view, repeated frames) and the clearance they leave
//! per sector.

use super::{PlanInput, Planner};

/// A fingerprint of a frame's input: sizes and the bits of every obstacle
/// point and a sample of the cloud (FNV-1a), to recognise a repeated frame.
fn digest(input: &PlanInput<'_>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: u64| {
        h ^= v;
        h = h.wrapping_mul(0x0100_0000_01b3);
    };
    eat(input.cloud.len() as u64);
    eat(input.obstacle_points.len() as u64);
    for q in input.obstacle_points.iter().chain(input.cloud.iter().step_by(97)) {
        eat(((q[0].to_bits() as u64) << 32) | q[1].to_bits() as u64);
        eat(q[2].to_bits() as u64);
    }
    h
}

impl Planner {
    /// Builds the obstacle points this frame plans with (rover frame, x/y):
    /// the frame's points within the height band, plus remembered points now
    /// out of the camera's view (the side of an obstacle being passed), kept
    /// until the rover has driven `memory_m` past them. Remembered points that
    /// are back in view are dropped: the frame shows whether they are still there.
    pub(super) fn merge_obstacles(&mut self, input: &PlanInput<'_>) {
        let p = self.params;
        // A repeat of the last frame (same pose and cloud size, as when a
        // simulator re-sends an instant) plans with exactly what that frame did.
        let digest = digest(input);
        let repeat = input.pose.is_some() && self.last_pose == input.pose && self.last_digest == digest;
        if repeat && p.memory_m > 0.0 {
            return;
        }
        self.merged.clear();
        for q in input.obstacle_points {
            let h = self.height(q, input.plane);
            if h >= p.min_obstacle_height_m && h <= p.max_obstacle_height_m {
                self.merged.push([q[0], q[1]]);
            }
        }
        let Some(pose) = input.pose.filter(|_| p.memory_m > 0.0) else {
            self.memory.clear();
            return;
        };
        if let Some(lp) = self.last_pose {
            self.travelled += (pose.x_m - lp.x_m).hypot(pose.y_m - lp.y_m);
        }
        self.frame_age += 1;
        self.last_pose = Some(pose);
        self.last_digest = digest;
        let now = self.frame_age as f32;
        let current = self.merged.len();
        let (s, c) = pose.yaw_rad.sin_cos();
        let cam = p.ground.camera_xy_m;
        let fov = p.ground.fov_half_deg.to_radians();
        let travelled = self.travelled;
        let mut memory = std::mem::take(&mut self.memory);
        memory.retain(|m| {
            if travelled - m[2] > p.memory_m || now - m[3] > p.memory_frames as f32 {
                return false;
            }
            let (dx, dy) = (m[0] - pose.x_m, m[1] - pose.y_m);
            let (x, y) = (c * dx + s * dy, -s * dx + c * dy);
            if x.hypot(y) > p.lookahead_m {
                return false;
            }
            let (cx, cy) = (x - cam[0], y - cam[1]);
            if cy.atan2(cx).abs() < fov && cx.hypot(cy) > 0.3 {
                return false;
            }
            self.merged.push([x, y]);
            true
        });
        // Remember this frame's points in the odometry frame, one per 5 cm cell.
        self.cells.clear();
        for q in &self.merged[..current] {
            let (ox, oy) = (pose.x_m + c * q[0] - s * q[1], pose.y_m + s * q[0] + c * q[1]);
            if self.cells.insert(((ox / 0.05).floor() as i32, (oy / 0.05).floor() as i32)) {
                memory.push([ox, oy, travelled, now]);
            }
        }
        if memory.len() > 20_000 {
            memory.drain(..memory.len() - 20_000);
        }
        self.memory = memory;
    }

    /// Per sector: distance the footprint's front travels before its corridor meets obstacle points.
    pub(super) fn obstacle_clearance(&mut self, sectors: &[f32]) {
        let p = self.params;
        let hw = p.half_width();
        let front = p.footprint_length_m / 2.0;
        self.clear.clear();
        for &th in sectors {
            let (s, c) = th.sin_cos();
            self.hits.clear();
            for q in &self.merged {
                let along = q[0] * c + q[1] * s;
                let lateral = -q[0] * s + q[1] * c;
                if along > 0.0 && lateral.abs() <= hw {
                    self.hits.push(along - front);
                }
            }
            let k = p.hit_points.min(self.hits.len());
            let d = if k == 0 || self.hits.len() < p.hit_points {
                p.lookahead_m
            } else {
                self.hits.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
                self.hits[k - 1].min(p.lookahead_m)
            };
            self.clear.push(d);
        }
    }
}
