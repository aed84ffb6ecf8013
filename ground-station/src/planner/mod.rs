//! Steering planner: obstacles in the rover frame to a Twist command.
//!
//! Rover frame (REP-103): x forward, y left, z up, origin on the ground under
//! the rover's centre. The planner is a sector-clearance (VFH-style) scheme
//! that accounts for the rover's footprint:
//!
//! 1. For each candidate heading θ (sectors of `sector_deg` within
//!    ±`max_steer_deg`), the *clearance* is how far the footprint (its width
//!    plus `margin_m` on each side) can travel along θ before touching an
//!    obstacle point, or reaching ground it has not seen (a drop-off, a hole).
//! 2. Among headings with clearance ≥ `stop_distance_m` (≥ `resume_distance_m`
//!    right after being blocked: hysteresis), it picks the one closest to the
//!    goal bearing, with a penalty for leaving the previous choice (hysteresis
//!    against oscillating between two gaps) and for small clearance.
//! 3. Speed: the rover must be able to stop within the clearance `d` left
//!    beyond the stop distance, given the latency `L` (capture → command
//!    applied, plus `reaction_s` until the next command) and its deceleration
//!    `a`: `v·L + v²/(2a) ≤ d`, i.e. **`v ≤ sqrt(a²L² + 2·a·d) − a·L`**.
//! 4. Boxed in (no heading qualifies): stop and turn in place, always the same
//!    way until clear; after `give_up_turn_deg` of turning without finding a
//!    way it stops for good (a dead end) until a way opens.
//! 5. No ground seen ahead (a drop-off, or a blind camera) that no obstacle
//!    explains: stop.
//!
//! Hazards count like obstacles: points below the ground (a ditch's floor)
//! and the first ground the camera should see but does not, on each line of
//! each sector. Both are remembered with the obstacles, in the odometry
//! frame. The goal bearing the sectors are scored against is the bearing of a
//! route round what the local map holds (`local_map`), so the rover heads for
//! the end of a kerb or a ditch across the way instead of stopping at it.
//!
//! Tracked moving obstacles come apart from the still points: each closes a
//! sector where the rover would meet its predicted path, its closing speed
//! counts in the stopping distance, and one coming at a boxed-in rover makes
//! it back off (`moving`).
//!
//! Files by concern: `params` ([`PlannerParams`], [`GroundCheckParams`],
//! [`PlannerParamError`]: defaults and validation), `obstacles` (the obstacle
//! points a frame plans with: height band, memory of points out of view,
//! repeated frames; and the clearance they leave per sector), `ground`
//! (heights above the ground, and the ground-ahead check on its grid),
//! `local_map` (the odometry-frame map and the route on it) and `moving`
//! ([`MovingObstacle`]: predicted paths, closing speed, backing off).
//! This module holds [`Planner`], [`PlanInput`] and [`Plan`], and the choice
//! of heading and speed. The behaviour tests, which drive [`Planner::plan`]
//! through all of these, are in `tests`.

mod ground;
mod local_map;
mod moving;
mod obstacles;
mod params;
#[cfg(test)]
mod tests;

pub use ground::height_above_ground;
pub use moving::MovingObstacle;
pub use params::{GroundCheckParams, PlannerParamError, PlannerParams};

use protocol::messages::{Pose2D, SteerReason, Twist};

use crate::pipeline::GroundSurface;

/// What the planner sees in one frame, all in the rover frame.
#[derive(Debug, Clone, Copy)]
pub struct PlanInput<'a> {
    /// Points of detected obstacles (clusters).
    pub obstacle_points: &'a [[f32; 3]],
    /// Points below the ground (a ditch's floor, the floor past a drop-off): hazards.
    pub hazard_points: &'a [[f32; 3]],
    /// The whole cloud (for the ground-ahead check).
    pub cloud: &'a [[f32; 3]],
    /// The ground the pipeline found; with none (or an implausible plane) z = 0, the mount's, is used.
    pub ground: &'a GroundSurface,
    /// The rover's odometry pose at capture.
    pub pose: Option<Pose2D>,
    /// Capture → command applied (s).
    pub latency_s: f32,
    /// Confirmed moving tracks (not in `obstacle_points`: their points are not remembered where they were).
    pub moving: &'a [MovingObstacle],
}

/// The planner's answer, with what it based it on (for displays and logs).
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub twist: Twist,
    pub reason: SteerReason,
    /// Chosen heading relative to the rover (rad, left positive), if driving.
    pub heading_rad: Option<f32>,
    /// Clearance along the chosen heading, or straight ahead when none (m).
    pub clearance_m: f32,
    /// Bearing of the goal relative to the rover (rad).
    pub goal_bearing_rad: f32,
    /// Distance to the goal (m), when goal and pose are known.
    pub goal_distance_m: Option<f32>,
    /// Bearing aimed for (rad): the route's round what the local map holds, else the goal's.
    pub aim_rad: f32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Boxed {
    /// +1 turns left, -1 right.
    dir: f32,
    turned_rad: f32,
    last_yaw: Option<f32>,
    /// Where the rover was when it got boxed in (odometry).
    origin: Option<[f32; 2]>,
}

/// The planner with its hysteresis state; one per rover.
#[derive(Debug, Clone)]
pub struct Planner {
    params: PlannerParams,
    prev_heading: Option<f32>,
    boxed: Option<Boxed>,
    gave_up: bool,
    // Reused per frame.
    /// Per sector: clearance left by everything, by still obstacles and ground only, by moving obstacles.
    clear: Vec<f32>,
    still_clear: Vec<f32>,
    moving_clear: Vec<moving::MovingClearance>,
    grid: Vec<u32>,
    hits: Vec<f32>,
    /// Obstacle points planned with this frame (rover frame x, y).
    merged: Vec<[f32; 2]>,
    /// The short memory: obstacle and hazard points seen, odometry frame.
    memory: Vec<obstacles::Remembered>,
    /// Hazards the ground check found this frame (rover frame x, y).
    hazards: Vec<[f32; 2]>,
    /// `merged[..current_obstacles]` are this frame's obstacle points, then up to
    /// `current` its hazard points; the rest are remembered.
    current_obstacles: usize,
    current: usize,
    local_map: local_map::LocalMap,
    frame_age: u64,
    /// Fingerprint of the last frame's input (see `obstacles::digest`).
    last_digest: u64,
    cells: std::collections::HashSet<(i32, i32, bool)>,
    last_pose: Option<Pose2D>,
    travelled: f32,
}

fn wrap(a: f32) -> f32 {
    let mut a = a % std::f32::consts::TAU;
    if a > std::f32::consts::PI {
        a -= std::f32::consts::TAU;
    } else if a < -std::f32::consts::PI {
        a += std::f32::consts::TAU;
    }
    a
}

impl Planner {
    pub fn new(params: PlannerParams) -> Result<Planner, PlannerParamError> {
        params.validate()?;
        Ok(Planner {
            params,
            prev_heading: None,
            boxed: None,
            gave_up: false,
            clear: Vec::new(),
            still_clear: Vec::new(),
            moving_clear: Vec::new(),
            grid: Vec::new(),
            hits: Vec::new(),
            merged: Vec::new(),
            memory: Vec::new(),
            hazards: Vec::new(),
            current_obstacles: 0,
            current: 0,
            local_map: Default::default(),
            cells: Default::default(),
            last_pose: None,
            travelled: 0.0,
            frame_age: 0,
            last_digest: 0,
        })
    }

    pub fn params(&self) -> &PlannerParams {
        &self.params
    }

    /// Sets the goal (odometry frame).
    pub fn set_goal(&mut self, goal: Option<[f32; 2]>) {
        self.params.goal = goal;
    }

    /// Headings of the sectors, right to left (rad).
    fn sectors(&self) -> Vec<f32> {
        let p = &self.params;
        let n = (p.max_steer_deg / p.sector_deg).floor() as i32;
        (-n..=n).map(|i| (i as f32 * p.sector_deg).to_radians()).collect()
    }

    /// The speed that still lets the rover stop within `d` metres: `sqrt(a²L² + 2ad) − aL`.
    pub fn safe_speed(&self, d: f32, latency_s: f32) -> f32 {
        let a = self.params.decel_mps2;
        let l = latency_s.max(0.0) + self.params.reaction_s;
        if d <= 0.0 {
            return 0.0;
        }
        ((a * a * l * l + 2.0 * a * d).sqrt() - a * l).max(0.0)
    }

    /// Plans one command.
    pub fn plan(&mut self, input: &PlanInput<'_>) -> Plan {
        let p = self.params;
        // Goal bearing and distance.
        let (goal_bearing, goal_dist) = match (p.goal, input.pose) {
            (Some(g), Some(pose)) => {
                let (dx, dy) = (g[0] - pose.x_m, g[1] - pose.y_m);
                (wrap(dy.atan2(dx) - pose.yaw_rad), Some((dx * dx + dy * dy).sqrt()))
            }
            _ => (0.0, None),
        };
        let stop = |reason, clearance_m| Plan {
            twist: Twist::STOP,
            reason,
            heading_rad: None,
            clearance_m,
            goal_bearing_rad: goal_bearing,
            goal_distance_m: goal_dist,
            aim_rad: goal_bearing,
        };
        if goal_dist.is_some_and(|d| d <= p.goal_tolerance_m) {
            self.boxed = None;
            return stop(SteerReason::GoalReached, f32::NAN);
        }
        if input.cloud.len() < p.ground.min_cloud_points {
            // A blind camera: nothing to base a move on.
            return stop(SteerReason::NoGround, 0.0);
        }
        let sectors = self.sectors();
        self.forget_trails(input.pose, input.moving);
        let fresh = self.merge_obstacles(input);
        self.obstacle_clearance(&sectors);
        self.moving_clearance(&sectors, input.moving, input.latency_s);
        let ground_clear = self.ground_clearance(&sectors, input);
        if let Some(pose) = input.pose.filter(|_| fresh && p.memory_m > 0.0) {
            let found: Vec<([f32; 2], bool)> = self.hazards.iter().map(|q| (*q, true)).collect();
            self.remember(pose, found);
        }
        // The route round what the local map holds sets the bearing to aim for.
        let route = self.route(input, fresh);
        // Without a route (none left, or no goal) the goal's own bearing is aimed for.
        let aim = route.unwrap_or(goal_bearing);
        let zero = sectors.len() / 2;
        // No ground right ahead that an obstacle does not explain (an obstacle occludes the ground behind it).
        let ahead_ground = ground_clear[zero];
        let ahead_obstacle = self.clear[zero].min(self.moving_clear[zero].clearance_m);
        if ahead_ground <= p.stop_distance_m && ahead_obstacle > ahead_ground + p.ground.cell_m {
            self.prev_heading = None;
            return stop(SteerReason::NoGround, ahead_ground.max(0.0));
        }
        for (c, g) in self.clear.iter_mut().zip(&ground_clear) {
            *c = c.min(*g);
        }
        // Still obstacles and ground limit the sweep into a heading; moving ones the heading itself.
        self.still_clear.clone_from(&self.clear);
        for (c, m) in self.clear.iter_mut().zip(&self.moving_clear) {
            *c = c.min(m.clearance_m);
        }
        let need = if self.boxed.is_some() || self.gave_up { p.resume_distance_m } else { p.stop_distance_m };
        let detour = p.max_detour_deg.to_radians();
        let target = aim.clamp(-p.max_steer_deg.to_radians(), p.max_steer_deg.to_radians());
        let mut best: Option<(usize, f32)> = None;
        let mut prev_choice: Option<(usize, f32)> = None;
        for (i, &th) in sectors.iter().enumerate() {
            let c = self.clear[i];
            if c < need || wrap(th - aim).abs() > detour {
                continue;
            }
            let mut cost = (th - target).abs() + p.clearance_cost * (1.0 - (c / p.lookahead_m).min(1.0));
            if let Some(prev) = self.prev_heading {
                cost += p.switch_cost_per_rad * (th - prev).abs();
                if (th - prev).abs() < 1e-4 {
                    prev_choice = Some((i, cost));
                }
            }
            if best.is_none_or(|(_, bc)| cost < bc) {
                best = Some((i, cost));
            }
        }
        // Keep the previous heading unless another is clearly better.
        if let (Some((pi, pc)), Some((_, bc))) = (prev_choice, best) {
            if pc - bc < p.switch_cost_per_rad * p.sector_deg.to_radians() * 2.0 {
                best = Some((pi, pc));
            }
        }
        let cramped = self.cramped();
        if cramped {
            // Something is inside the turning circle: the corners would swing into
            // it, so only straight ahead is allowed.
            best = (self.clear[zero] >= need).then_some((zero, 0.0));
        }
        let Some((bi, _)) = best else { return self.boxed_in(input, aim, goal_bearing, goal_dist, zero, cramped) };
        // The dead-end memory lasts until the rover got away from where it was boxed in.
        let escaped = match (self.boxed, input.pose) {
            (Some(b), Some(q)) => b.origin.is_none_or(|o| (q.x_m - o[0]).hypot(q.y_m - o[1]) > p.escape_distance_m),
            _ => true,
        };
        if escaped {
            self.boxed = None;
            self.gave_up = false;
        }
        let th = sectors[bi];
        self.prev_heading = Some(th);
        // The rover sweeps from straight ahead to the chosen heading: the least clearance on the way counts.
        let (lo, hi) = if bi < zero { (bi, zero) } else { (zero, bi) };
        let sweep = self.still_clear[lo..=hi].iter().copied().fold(f32::INFINITY, f32::min);
        let mut v = self.safe_speed(sweep - p.brake_buffer_m, input.latency_s).min(p.max_linear_mps);
        // Something coming along the heading: stop short of it, with the gap closing from both ends.
        let mc = self.moving_clear[bi];
        let yielding = mc.clearance_m < p.lookahead_m;
        if yielding {
            v = v.min(self.safe_speed_closing(mc.clearance_m - p.brake_buffer_m, input.latency_s, mc.closing_mps));
        }
        // Slow into turns and when the way is behind; come to a stop at the goal.
        v *= th.cos().max(0.0) * aim.cos().max(0.0);
        if let Some(d) = goal_dist {
            v = v.min(self.safe_speed(d, 0.0).max(0.05));
        }
        let at_edge = th.abs() >= p.max_steer_deg.to_radians() - 1e-3 && th.signum() == aim.signum();
        let w = if cramped {
            0.0
        } else if (aim.abs() > p.max_steer_deg.to_radians() && at_edge) || aim.abs() >= std::f32::consts::FRAC_PI_2 {
            // The way is outside the view on the side we steer to, or beside or behind
            // the rover (no speed then): turn towards it.
            aim.signum() * p.max_angular_radps
        } else {
            (p.heading_gain * th).clamp(-p.max_angular_radps, p.max_angular_radps)
        };
        let limited = self.clear[bi] < p.lookahead_m || (th - target).abs() > p.sector_deg.to_radians();
        Plan {
            twist: Twist { linear_mps: v, angular_radps: w },
            reason: if yielding {
                SteerReason::Yield
            } else if limited {
                SteerReason::Obstacle
            } else {
                SteerReason::Clear
            },
            heading_rad: Some(th),
            clearance_m: self.clear[bi],
            goal_bearing_rad: goal_bearing,
            goal_distance_m: goal_dist,
            aim_rad: aim,
        }
    }

    /// Takes this frame into the local map (unless it repeats the last) and
    /// returns the bearing of the route to the goal, if there is a goal, a
    /// pose and a route.
    fn route(&mut self, input: &PlanInput<'_>, fresh: bool) -> Option<f32> {
        let p = self.params;
        let (Some(goal), Some(pose)) = (p.goal, input.pose) else { return None };
        if !p.route {
            return None;
        }
        if fresh {
            // What was seen: obstacles, ground seen below where it should be, and ground
            // that should have been seen but was not (only a cost to the route: it is
            // also what a ramp's crest looks like from below).
            let mut seen: Vec<([f32; 2], local_map::Kind)> = Vec::with_capacity(self.current + self.hazards.len());
            seen.extend(self.merged[..self.current].iter().enumerate().map(|(i, q)| {
                (*q, if i >= self.current_obstacles { local_map::Kind::Hazard } else { local_map::Kind::Obstacle })
            }));
            seen.extend(self.hazards.iter().map(|q| (*q, local_map::Kind::Unseen)));
            let g = p.ground;
            let view = local_map::View {
                camera: g.camera_xy_m,
                half_fov_rad: g.fov_half_deg.to_radians(),
                near_m: g.near_m - g.camera_xy_m[0],
                obstacle_m: p.lookahead_m,
                // Sunken ground hides behind its own edge as the rover comes closer:
                // not seeing it then is no sign it has gone (seeing ground there is).
                hazard_m: 0.0,
            };
            let mut map = std::mem::take(&mut self.local_map);
            map.update(pose, self.travelled, &seen, &view, p.map_forget_m, |x, y| self.saw_ground(x, y));
            self.local_map = map;
        }
        self.local_map.route_bearing(pose, goal, p.half_width())
    }

    /// No heading qualifies: turn in place (the same way as last time), or stop for good after a full turn.
    fn boxed_in(&mut self, input: &PlanInput<'_>, aim: f32, goal_bearing: f32, goal_dist: Option<f32>, zero: usize, cramped: bool) -> Plan {
        let p = self.params;
        self.prev_heading = None;
        let clearance = self.clear[zero];
        let plan = |twist, reason| Plan { twist, reason, heading_rad: None, clearance_m: clearance, goal_bearing_rad: goal_bearing, goal_distance_m: goal_dist, aim_rad: aim };
        // Something is coming at the rover: get out of its way (back off, or edge
        // forward where still obstacles leave room) rather than wait to be hit.
        if self.threatened(input.moving) {
            return plan(self.evade(input), SteerReason::Yield);
        }
        let yaw = input.pose.map(|q| q.yaw_rad);
        let mut b = self.boxed.unwrap_or_else(|| {
            // Turn towards the side with more room (sum of clearances), the goal's side on a tie.
            let left: f32 = self.clear[zero + 1..].iter().sum();
            let right: f32 = self.clear[..zero].iter().sum();
            let dir = if (left - right).abs() > 1e-3 { (left - right).signum() } else if aim >= 0.0 { 1.0 } else { -1.0 };
            Boxed { dir, turned_rad: 0.0, last_yaw: yaw, origin: input.pose.map(|q| [q.x_m, q.y_m]) }
        });
        if let (Some(y), Some(ly)) = (yaw, b.last_yaw) {
            b.turned_rad += wrap(y - ly).abs();
        }
        b.last_yaw = yaw;
        self.boxed = Some(b);
        if self.gave_up || b.turned_rad >= p.give_up_turn_deg.to_radians() {
            self.gave_up = true;
            return plan(Twist::STOP, SteerReason::Blocked);
        }
        if cramped {
            return plan(Twist::STOP, SteerReason::Blocked);
        }
        plan(Twist { linear_mps: 0.0, angular_radps: b.dir * p.turn_in_place_radps.min(p.max_angular_radps) }, SteerReason::Blocked)
    }

    /// Whether an obstacle point lies inside the circle the footprint sweeps when turning in place.
    fn cramped(&self) -> bool {
        let p = &self.params;
        let r = (p.footprint_length_m.powi(2) + p.footprint_width_m.powi(2)).sqrt() / 2.0 + p.turn_margin_m;
        self.merged.iter().any(|q| q[0] * q[0] + q[1] * q[1] < r * r)
    }
}
