//! The obstacle points a frame plans with (the height band, hazards, the
//! short memory of points out of the camera's view, repeated frames) and the
//! clearance they leave per sector.

use protocol::messages::Pose2D;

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
    eat(input.hazard_points.len() as u64);
    for q in input.obstacle_points.iter().chain(input.cloud.iter().step_by(97)) {
        eat(((q[0].to_bits() as u64) << 32) | q[1].to_bits() as u64);
        eat(q[2].to_bits() as u64);
    }
    h
}

/// A point of the planner's short memory (what the sectors still avoid once it
/// has left the view), in the odometry frame; the route's map is `local_map`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Remembered {
    pub xy: [f32; 2],
    /// Distance the rover had travelled, and the frame count, when it was seen.
    pub travelled: f32,
    pub frame: u64,
    /// A hazard (missing or sunken ground) rather than an obstacle: it does
    /// not move, so only distance travelled ages it, and it stays in memory
    /// while it lies in the camera's blind zone near the rover.
    pub hazard: bool,
}

impl Planner {
    /// Builds the obstacle points this frame plans with (rover frame, x/y):
    /// the frame's points within the height band and its hazard points, plus
    /// remembered points now out of the camera's view (the side of an obstacle
    /// being passed, a ditch turned away from), kept until the rover has driven
    /// `memory_m` (hazards: `hazard_memory_m`) past them. Remembered points
    /// that are back in view are dropped: the frame shows whether they are
    /// still there. Returns false for a repeat of the last frame, which plans
    /// with exactly what that frame did.
    pub(super) fn merge_obstacles(&mut self, input: &PlanInput<'_>) -> bool {
        let p = self.params;
        // A repeat of the last frame (same pose and cloud size, as when a
        // simulator re-sends an instant) plans with exactly what that frame did.
        let digest = digest(input);
        let repeat = input.pose.is_some() && self.last_pose == input.pose && self.last_digest == digest;
        if repeat && p.memory_m > 0.0 {
            return false;
        }
        self.merged.clear();
        for q in input.obstacle_points {
            let h = self.height(q, input.ground);
            if h >= p.min_obstacle_height_m && h <= p.max_obstacle_height_m {
                self.merged.push([q[0], q[1]]);
            }
        }
        let obstacles = self.merged.len();
        self.merged.extend(input.hazard_points.iter().filter(|q| q[0].hypot(q[1]) <= p.lookahead_m).map(|q| [q[0], q[1]]));
        self.current_obstacles = obstacles;
        self.current = self.merged.len();
        let Some(pose) = input.pose.filter(|_| p.memory_m > 0.0) else {
            self.memory.clear();
            self.local_map.clear();
            return true;
        };
        if let Some(lp) = self.last_pose {
            self.travelled += (pose.x_m - lp.x_m).hypot(pose.y_m - lp.y_m);
        }
        self.frame_age += 1;
        self.last_pose = Some(pose);
        self.last_digest = digest;
        let now = self.frame_age;
        let current = self.merged.len();
        let body = pose.frame();
        let cam = p.ground.camera_xy_m;
        let fov = p.ground.fov_half_deg.to_radians();
        let travelled = self.travelled;
        let mut memory = std::mem::take(&mut self.memory);
        memory.retain(|m| {
            let age_m = travelled - m.travelled;
            if (m.hazard && age_m > p.hazard_memory_m) || (!m.hazard && (age_m > p.memory_m || now - m.frame > p.memory_frames as u64)) {
                return false;
            }
            let [x, y] = body.to_body(m.xy);
            if x.hypot(y) > p.lookahead_m {
                return false;
            }
            let (cx, cy) = (x - cam[0], y - cam[1]);
            // Ground closer than near_m is below the camera's view: a hazard there stays remembered.
            let visible_from = if m.hazard { p.ground.near_m - cam[0] } else { 0.3 };
            if cy.atan2(cx).abs() < fov && cx.hypot(cy) > visible_from {
                return false;
            }
            self.merged.push([x, y]);
            true
        });
        self.memory = memory;
        // Remember this frame's points in the odometry frame.
        let seen: Vec<([f32; 2], bool)> = self.merged[..current].iter().enumerate().map(|(i, q)| (*q, i >= obstacles)).collect();
        self.remember(pose, seen);
        true
    }

    /// Adds points seen in this frame (rover frame; `true` for hazards) to the
    /// memory, one per 5 cm cell, capped in size (oldest go first).
    pub(super) fn remember(&mut self, pose: Pose2D, points: impl IntoIterator<Item = ([f32; 2], bool)>) {
        let body = pose.frame();
        self.cells.clear();
        for (q, hazard) in points {
            let [ox, oy] = body.to_odom(q);
            if self.cells.insert(((ox / 0.05).floor() as i32, (oy / 0.05).floor() as i32, hazard)) {
                self.memory.push(Remembered { xy: [ox, oy], travelled: self.travelled, frame: self.frame_age, hazard });
            }
        }
        if self.memory.len() > 20_000 {
            self.memory.drain(..self.memory.len() - 20_000);
        }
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
