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

use protocol::messages::{Pose2D, SteerReason, Twist};
use serde::{Deserialize, Serialize};

/// Errors in planner parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("planner parameter {name}: {problem}")]
pub struct PlannerParamError {
    pub name: &'static str,
    pub problem: String,
}

/// The "is there ground ahead" check.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundCheckParams {
    /// Points within this of the ground plane count as ground (m).
    pub tolerance_m: f32,
    /// The check covers `near_m..far_m` ahead of the rover's centre (m). `near_m`
    /// must be beyond the camera's blind zone (where the image's lower edge meets the ground).
    pub near_m: f32,
    pub far_m: f32,
    /// Grid cell edge (m) and points a cell needs to count as seen ground.
    pub cell_m: f32,
    pub min_points_per_cell: u32,
    /// Half the camera's horizontal field of view, less a safety band (deg):
    /// ground outside it is not expected to be seen.
    pub fov_half_deg: f32,
    /// Camera position in the rover frame (x forward, y left), the apex of the field of view.
    pub camera_xy_m: [f32; 2],
    /// Fewer points than this in the whole cloud means the camera is blind.
    pub min_cloud_points: usize,
    /// A fitted plane further than this from z = 0 is not the ground under the rover (m).
    pub max_plane_offset_m: f32,
}

impl Default for GroundCheckParams {
    fn default() -> Self {
        GroundCheckParams {
            tolerance_m: 0.04,
            near_m: 0.5,
            far_m: 1.3,
            cell_m: 0.1,
            min_points_per_cell: 3,
            fov_half_deg: 38.0,
            camera_xy_m: [0.1, 0.0],
            min_cloud_points: 200,
            max_plane_offset_m: 0.1,
        }
    }
}

/// Planner parameters (ROS units: m, m/s, rad/s; angles in degrees where named).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerParams {
    /// Footprint rectangle centred on the rover origin (m).
    pub footprint_length_m: f32,
    pub footprint_width_m: f32,
    /// Extra lateral room kept on each side of the footprint (m).
    pub margin_m: f32,
    pub max_linear_mps: f32,
    pub max_angular_radps: f32,
    /// Deceleration the rover can rely on when stopping (m/s²).
    pub decel_mps2: f32,
    /// Added to the measured latency: time until the next command can change course (s).
    pub reaction_s: f32,
    pub sector_deg: f32,
    /// Candidate headings lie within ±this of straight ahead (inside the camera's view).
    pub max_steer_deg: f32,
    /// Clearance beyond this counts as fully open (m).
    pub lookahead_m: f32,
    /// A heading with less clearance than this is not driven (m).
    pub stop_distance_m: f32,
    /// Speed is limited so the rover could stop this far short of the nearest
    /// obstacle on its way (m); below `stop_distance_m` so the rover reaches
    /// the blocked state at a crawl instead of creeping towards it forever.
    pub brake_buffer_m: f32,
    /// Room kept around the turning circle (the footprint's half-diagonal) when turning in place (m).
    pub turn_margin_m: f32,
    /// After being blocked, a heading needs this much clearance to drive again (m).
    pub resume_distance_m: f32,
    /// Turn rate per radian of heading error (1/s).
    pub heading_gain: f32,
    /// Cost of leaving the previous heading, per radian of change (hysteresis).
    pub switch_cost_per_rad: f32,
    /// Cost for clearance short of the lookahead (at zero clearance).
    pub clearance_cost: f32,
    /// Goal in the odometry frame (x forward at start, y left), if any; without
    /// one (or without odometry) the goal bearing is straight ahead.
    pub goal: Option<[f32; 2]>,
    pub goal_tolerance_m: f32,
    /// Headings further than this from the goal bearing are not taken (deg).
    pub max_detour_deg: f32,
    /// Turning in place this much while boxed in means a dead end: stop (deg).
    pub give_up_turn_deg: f32,
    /// The boxed-in state (and its turn count) is forgotten only once the rover
    /// is this far from where it began (m), so a dead end is not retried forever.
    pub escape_distance_m: f32,
    /// In-place turn rate when boxed in (rad/s).
    pub turn_in_place_radps: f32,
    /// Obstacle points count only between these heights above the ground (m):
    /// lower is ground noise, higher passes over the rover.
    pub min_obstacle_height_m: f32,
    pub max_obstacle_height_m: f32,
    /// Obstacle points that leave the camera's view are remembered until the
    /// rover has driven this far (m); 0 turns the memory off.
    pub memory_m: f32,
    /// ...and for at most this many frames, so a moving obstacle's trail fades.
    pub memory_frames: u32,
    /// A heading is blocked at the distance of the n-th nearest point in its
    /// corridor (n > 1 ignores single speckle points).
    pub hit_points: usize,
    pub ground: GroundCheckParams,
}

impl Default for PlannerParams {
    fn default() -> Self {
        PlannerParams {
            footprint_length_m: 0.4,
            footprint_width_m: 0.4,
            margin_m: 0.05,
            max_linear_mps: 0.5,
            max_angular_radps: 1.2,
            decel_mps2: 0.8,
            reaction_s: 0.1,
            sector_deg: 4.0,
            max_steer_deg: 36.0,
            lookahead_m: 2.5,
            stop_distance_m: 0.2,
            brake_buffer_m: 0.12,
            resume_distance_m: 0.4,
            heading_gain: 1.8,
            switch_cost_per_rad: 0.3,
            clearance_cost: 1.5,
            goal: None,
            goal_tolerance_m: 0.25,
            max_detour_deg: 90.0,
            give_up_turn_deg: 400.0,
            escape_distance_m: 0.5,
            turn_in_place_radps: 0.8,
            turn_margin_m: 0.02,
            min_obstacle_height_m: 0.05,
            max_obstacle_height_m: 1.2,
            hit_points: 2,
            memory_m: 1.0,
            memory_frames: 20,
            ground: GroundCheckParams::default(),
        }
    }
}

impl PlannerParams {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), PlannerParamError> {
        let err = |name: &'static str, problem: String| Err(PlannerParamError { name, problem });
        let positive = [
            ("footprint_length_m", self.footprint_length_m),
            ("footprint_width_m", self.footprint_width_m),
            ("max_linear_mps", self.max_linear_mps),
            ("max_angular_radps", self.max_angular_radps),
            ("decel_mps2", self.decel_mps2),
            ("sector_deg", self.sector_deg),
            ("max_steer_deg", self.max_steer_deg),
            ("lookahead_m", self.lookahead_m),
            ("heading_gain", self.heading_gain),
            ("goal_tolerance_m", self.goal_tolerance_m),
            ("max_detour_deg", self.max_detour_deg),
            ("give_up_turn_deg", self.give_up_turn_deg),
            ("escape_distance_m", self.escape_distance_m),
            ("turn_in_place_radps", self.turn_in_place_radps),
            ("max_obstacle_height_m", self.max_obstacle_height_m),
            ("ground.tolerance_m", self.ground.tolerance_m),
            ("ground.cell_m", self.ground.cell_m),
            ("ground.fov_half_deg", self.ground.fov_half_deg),
            ("ground.max_plane_offset_m", self.ground.max_plane_offset_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return err(name, format!("must be > 0 and finite, got {v}"));
            }
        }
        let non_negative = [
            ("margin_m", self.margin_m),
            ("reaction_s", self.reaction_s),
            ("stop_distance_m", self.stop_distance_m),
            ("brake_buffer_m", self.brake_buffer_m),
            ("turn_margin_m", self.turn_margin_m),
            ("switch_cost_per_rad", self.switch_cost_per_rad),
            ("clearance_cost", self.clearance_cost),
            ("min_obstacle_height_m", self.min_obstacle_height_m),
            ("memory_m", self.memory_m),
            ("ground.near_m", self.ground.near_m),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return err(name, format!("must be >= 0 and finite, got {v}"));
            }
        }
        if self.resume_distance_m < self.stop_distance_m || !self.resume_distance_m.is_finite() {
            return err("resume_distance_m", format!("must be >= stop_distance_m ({}), got {}", self.stop_distance_m, self.resume_distance_m));
        }
        if self.max_steer_deg > 90.0 || self.sector_deg > self.max_steer_deg {
            return err("max_steer_deg/sector_deg", format!("need sector_deg <= max_steer_deg <= 90, got {} and {}", self.sector_deg, self.max_steer_deg));
        }
        if self.min_obstacle_height_m >= self.max_obstacle_height_m {
            return err("min_obstacle_height_m", "must be below max_obstacle_height_m".into());
        }
        if self.hit_points == 0 {
            return err("hit_points", "must be at least 1".into());
        }
        if !self.ground.far_m.is_finite() || self.ground.far_m <= self.ground.near_m {
            return err("ground.far_m", format!("must be finite and > ground.near_m ({}), got {}", self.ground.near_m, self.ground.far_m));
        }
        if let Some(g) = self.goal {
            if !g.iter().all(|v| v.is_finite()) {
                return err("goal", format!("must be finite, got {g:?}"));
            }
        }
        Ok(())
    }

    fn half_width(&self) -> f32 {
        self.footprint_width_m / 2.0 + self.margin_m
    }
}

/// What the planner sees in one frame, all in the rover frame.
#[derive(Debug, Clone, Copy)]
pub struct PlanInput<'a> {
    /// Points of detected obstacles (clusters).
    pub obstacle_points: &'a [[f32; 3]],
    /// The whole cloud (for the ground-ahead check).
    pub cloud: &'a [[f32; 3]],
    /// Ground plane `a x + b y + c z + d = 0` if one was found; otherwise z = 0 (the mount) is used.
    pub plane: Option<[f32; 4]>,
    /// The rover's odometry pose at capture.
    pub pose: Option<Pose2D>,
    /// Capture → command applied (s).
    pub latency_s: f32,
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
    clear: Vec<f32>,
    grid: Vec<u32>,
    hits: Vec<f32>,
    /// Obstacle points planned with this frame (rover frame x, y).
    merged: Vec<[f32; 2]>,
    /// Remembered obstacle points: odometry x, y, the distance travelled and the frame count when seen.
    memory: Vec<[f32; 4]>,
    frame_age: u64,
    /// Fingerprint of the last frame's input (see [`digest`]).
    last_digest: u64,
    cells: std::collections::HashSet<(i32, i32)>,
    last_pose: Option<Pose2D>,
    travelled: f32,
}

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
            grid: Vec::new(),
            hits: Vec::new(),
            merged: Vec::new(),
            memory: Vec::new(),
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
        self.merge_obstacles(input);
        self.obstacle_clearance(&sectors);
        let ground_clear = self.ground_clearance(&sectors, input);
        let zero = sectors.len() / 2;
        // No ground right ahead that an obstacle does not explain (an obstacle occludes the ground behind it).
        let ahead_ground = ground_clear[zero];
        if ahead_ground <= p.stop_distance_m && self.clear[zero] > ahead_ground + p.ground.cell_m {
            self.prev_heading = None;
            return stop(SteerReason::NoGround, ahead_ground.max(0.0));
        }
        for (c, g) in self.clear.iter_mut().zip(&ground_clear) {
            *c = c.min(*g);
        }
        let need = if self.boxed.is_some() || self.gave_up { p.resume_distance_m } else { p.stop_distance_m };
        let detour = p.max_detour_deg.to_radians();
        let target = goal_bearing.clamp(-p.max_steer_deg.to_radians(), p.max_steer_deg.to_radians());
        let mut best: Option<(usize, f32)> = None;
        let mut prev_choice: Option<(usize, f32)> = None;
        for (i, &th) in sectors.iter().enumerate() {
            let c = self.clear[i];
            if c < need || wrap(th - goal_bearing).abs() > detour {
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
        let Some((bi, _)) = best else { return self.boxed_in(input, goal_bearing, goal_dist, zero, cramped) };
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
        let sweep = self.clear[lo..=hi].iter().copied().fold(f32::INFINITY, f32::min);
        let mut v = self.safe_speed(sweep - p.brake_buffer_m, input.latency_s).min(p.max_linear_mps);
        // Slow into turns and when the goal is behind; come to a stop at the goal.
        v *= th.cos().max(0.0) * goal_bearing.cos().max(0.0);
        if let Some(d) = goal_dist {
            v = v.min(self.safe_speed(d, 0.0).max(0.05));
        }
        let at_edge = th.abs() >= p.max_steer_deg.to_radians() - 1e-3 && th.signum() == goal_bearing.signum();
        let w = if cramped {
            0.0
        } else if goal_bearing.abs() > p.max_steer_deg.to_radians() && at_edge {
            // The goal is outside the view, on the side we steer to: turn towards it.
            goal_bearing.signum() * p.max_angular_radps
        } else {
            (p.heading_gain * th).clamp(-p.max_angular_radps, p.max_angular_radps)
        };
        let limited = self.clear[bi] < p.lookahead_m || (th - target).abs() > p.sector_deg.to_radians();
        Plan {
            twist: Twist { linear_mps: v, angular_radps: w },
            reason: if limited { SteerReason::Obstacle } else { SteerReason::Clear },
            heading_rad: Some(th),
            clearance_m: self.clear[bi],
            goal_bearing_rad: goal_bearing,
            goal_distance_m: goal_dist,
        }
    }

    /// No heading qualifies: turn in place (the same way as last time), or stop for good after a full turn.
    fn boxed_in(&mut self, input: &PlanInput<'_>, goal_bearing: f32, goal_dist: Option<f32>, zero: usize, cramped: bool) -> Plan {
        let p = self.params;
        self.prev_heading = None;
        let yaw = input.pose.map(|q| q.yaw_rad);
        let mut b = self.boxed.unwrap_or_else(|| {
            // Turn towards the side with more room (sum of clearances), the goal's side on a tie.
            let left: f32 = self.clear[zero + 1..].iter().sum();
            let right: f32 = self.clear[..zero].iter().sum();
            let dir = if (left - right).abs() > 1e-3 { (left - right).signum() } else if goal_bearing >= 0.0 { 1.0 } else { -1.0 };
            Boxed { dir, turned_rad: 0.0, last_yaw: yaw, origin: input.pose.map(|q| [q.x_m, q.y_m]) }
        });
        if let (Some(y), Some(ly)) = (yaw, b.last_yaw) {
            b.turned_rad += wrap(y - ly).abs();
        }
        b.last_yaw = yaw;
        self.boxed = Some(b);
        let clearance = self.clear[zero];
        let plan = |twist, reason| Plan { twist, reason, heading_rad: None, clearance_m: clearance, goal_bearing_rad: goal_bearing, goal_distance_m: goal_dist };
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

    /// Builds the obstacle points this frame plans with (rover frame, x/y):
    /// the frame's points within the height band, plus remembered points now
    /// out of the camera's view (the side of an obstacle being passed), kept
    /// until the rover has driven `memory_m` past them. Remembered points that
    /// are back in view are dropped: the frame shows whether they are still there.
    fn merge_obstacles(&mut self, input: &PlanInput<'_>) {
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

    /// Height of a point above the ground. The fitted plane is used only if it
    /// is plausibly the ground under the rover (level and within
    /// `ground.max_plane_offset_m` of z = 0, where the mount puts it): RANSAC
    /// can prefer a larger surface, such as the floor below a drop-off.
    fn height(&self, q: &[f32; 3], plane: Option<[f32; 4]>) -> f32 {
        let off = self.params.ground.max_plane_offset_m;
        match plane.filter(|pl| pl[2].abs() > 0.95 && pl[3].abs() < off) {
            // Signed distance above the plane, normal oriented up.
            Some(pl) => pl[2].signum() * (pl[0] * q[0] + pl[1] * q[1] + pl[2] * q[2] + pl[3]),
            None => q[2],
        }
    }

    /// Per sector: distance the footprint's front travels before its corridor meets obstacle points.
    fn obstacle_clearance(&mut self, sectors: &[f32]) {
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

    /// Per sector: distance the footprint's front travels before reaching
    /// ground the camera should see but does not.
    fn ground_clearance(&mut self, sectors: &[f32], input: &PlanInput<'_>) -> Vec<f32> {
        let p = self.params;
        let g = p.ground;
        let hw = p.half_width();
        let reach = g.far_m + hw;
        let grid = Grid { x0: 0.0, y0: -reach, cell: g.cell_m, nx: (reach / g.cell_m).ceil() as usize + 1, ny: (2.0 * reach / g.cell_m).ceil() as usize + 1 };
        self.grid.clear();
        self.grid.resize(grid.nx * grid.ny, 0);
        for q in input.cloud {
            if self.height(q, input.plane).abs() <= g.tolerance_m {
                if let Some(i) = grid.index(q[0], q[1]) {
                    self.grid[i] += 1;
                }
            }
        }
        let fov = g.fov_half_deg.to_radians();
        let front = p.footprint_length_m / 2.0;
        let mut out = Vec::with_capacity(sectors.len());
        for (k, &th) in sectors.iter().enumerate() {
            let (s, c) = th.sin_cos();
            let mut d = f32::INFINITY;
            let mut along = g.near_m;
            'walk: while along <= g.far_m {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A ground grid like a camera sees it: points every 2 cm over x in 0.3..`to_x`, |y| < 2.
    fn ground(to_x: f32) -> Vec<[f32; 3]> {
        let mut v = Vec::new();
        let mut x = 0.3;
        while x < to_x {
            let mut y = -2.0;
            while y < 2.0 {
                v.push([x, y, 0.0]);
                y += 0.02;
            }
            x += 0.02;
        }
        v
    }

    /// A box of obstacle points (surface sampled every 2 cm) and, as a camera would,
    /// with the ground behind it removed.
    fn block(x0: f32, x1: f32, y0: f32, y1: f32) -> Vec<[f32; 3]> {
        let mut v = Vec::new();
        let mut x = x0;
        while x <= x1 {
            let mut y = y0;
            while y <= y1 {
                for z in [0.1, 0.2, 0.3] {
                    v.push([x, y, z]);
                }
                y += 0.02;
            }
            x += 0.02;
        }
        v
    }

    fn plan(pl: &mut Planner, obstacles: &[[f32; 3]], cloud: &[[f32; 3]], pose: Option<Pose2D>) -> Plan {
        pl.plan(&PlanInput { obstacle_points: obstacles, cloud, plane: Some([0.0, 0.0, 1.0, 0.0]), pose, latency_s: 0.1 })
    }

    fn planner() -> Planner {
        Planner::new(PlannerParams::default()).unwrap()
    }

    #[test]
    fn open_ground_drives_straight_at_full_speed() {
        let mut pl = planner();
        let g = ground(3.0);
        let out = plan(&mut pl, &[], &g, None);
        assert_eq!(out.reason, SteerReason::Clear);
        assert!((out.twist.linear_mps - 0.5).abs() < 1e-6, "{out:?}");
        assert!(out.twist.angular_radps.abs() < 1e-6);
    }

    #[test]
    fn obstacle_ahead_steers_around_it() {
        let mut pl = planner();
        let g = ground(3.0);
        // A box 1.2 m ahead, offset to the right: the rover should go left.
        let obs = block(1.2, 1.5, -0.5, 0.1);
        let out = plan(&mut pl, &obs, &g, None);
        assert_eq!(out.reason, SteerReason::Obstacle);
        assert!(out.twist.angular_radps > 0.0, "turns left, away from the box: {out:?}");
        let th = out.heading_rad.unwrap();
        // Check the chosen corridor really misses the box.
        let hw = 0.25;
        for q in &obs {
            let lateral = -q[0] * th.sin() + q[1] * th.cos();
            assert!(lateral.abs() > hw, "corridor at {th} touches {q:?}");
        }
    }

    #[test]
    fn speed_obeys_the_stopping_formula() {
        let mut pl = planner();
        let a = pl.params().decel_mps2;
        // v·L + v²/2a = d for the speed returned.
        for (d, l) in [(0.5f32, 0.1f32), (1.0, 0.3), (0.05, 0.0)] {
            let v = pl.safe_speed(d, l);
            let lt = l + pl.params().reaction_s;
            assert!((v * lt + v * v / (2.0 * a) - d).abs() < 1e-4, "d={d} l={l} v={v}");
        }
        assert_eq!(pl.safe_speed(-1.0, 0.1), 0.0);
        assert!(pl.safe_speed(1.0, 0.5) < pl.safe_speed(1.0, 0.05), "more latency, slower");
        // A wall across the way 0.6 m ahead of the front: speed limited accordingly.
        let g = ground(3.0);
        let wall = block(0.8, 0.85, -2.0, 2.0);
        let out = plan(&mut pl, &wall, &g, None);
        let clear = 0.8 - 0.2;
        assert!(out.twist.linear_mps <= pl.safe_speed(clear - pl.params().brake_buffer_m, 0.1) + 1e-4, "{out:?}");
        assert!(out.twist.linear_mps > 0.0);
    }

    #[test]
    fn boxed_in_turns_in_place_then_gives_up() {
        // The same view at every heading (not a real room): no memory, or it would remember a ring of walls.
        let mut pl = Planner::new(PlannerParams { memory_m: 0.0, ..Default::default() }).unwrap();
        let g = ground(3.0);
        // 0.15 m from the front (< stop distance), but outside the turning circle.
        let wall = block(0.35, 0.4, -2.0, 2.0);
        let mut yaw = 0.0f32;
        let first = plan(&mut pl, &wall, &g, Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: yaw }));
        assert_eq!(first.reason, SteerReason::Blocked);
        assert_eq!(first.twist.linear_mps, 0.0);
        assert!(first.twist.angular_radps != 0.0);
        let dir = first.twist.angular_radps.signum();
        // The same view after every turn step (a closed box): keeps the same direction, then stops.
        let mut stopped = false;
        for _ in 0..200 {
            yaw = wrap(yaw + dir * 0.1);
            let out = plan(&mut pl, &wall, &g, Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: yaw }));
            assert_eq!(out.reason, SteerReason::Blocked);
            if out.twist == Twist::STOP {
                stopped = true;
                break;
            }
            assert_eq!(out.twist.angular_radps.signum(), dir, "turn direction is sticky");
        }
        assert!(stopped, "gives up after a full turn");
        // A way opens: it drives again.
        let out = plan(&mut pl, &[], &g, Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: yaw }));
        assert!(out.twist.linear_mps > 0.0, "{out:?}");
    }

    #[test]
    fn obstacle_inside_the_turning_circle_means_stop_not_turn() {
        let mut pl = planner();
        let g = ground(3.0);
        let mut obs = block(0.35, 0.4, -2.0, 2.0);
        obs.extend(block(0.2, 0.25, 0.2, 0.25)); // right at the front-left corner
        let out = plan(&mut pl, &obs, &g, None);
        assert_eq!((out.reason, out.twist), (SteerReason::Blocked, Twist::STOP));
    }

    #[test]
    fn no_ground_ahead_stops() {
        let mut pl = planner();
        // The ground ends 0.45 m ahead (a ledge, already in the blind zone): nothing beyond it.
        let g = ground(0.45);
        let out = plan(&mut pl, &[], &g, None);
        assert_eq!((out.reason, out.twist), (SteerReason::NoGround, Twist::STOP), "{out:?}");
        // Ground ending a little further away only slows the rover.
        let g = ground(0.55);
        let far = plan(&mut planner(), &[], &g, None);
        assert!(far.twist.linear_mps > 0.0 && far.twist.linear_mps < 0.5, "{far:?}");
    }

    #[test]
    fn a_plane_far_below_is_not_the_ground() {
        // RANSAC locked onto the floor 1 m below a ledge: the ground ahead must still count as missing.
        let mut pl = planner();
        let mut cloud = ground(0.45);
        cloud.extend(ground(3.0).into_iter().filter(|q| q[0] > 1.0).map(|q| [q[0], q[1], -1.0]));
        let out = pl.plan(&PlanInput {
            obstacle_points: &[],
            cloud: &cloud,
            plane: Some([0.0, 0.0, 1.0, 1.0]),
            pose: None,
            latency_s: 0.1,
        });
        assert_eq!((out.reason, out.twist), (SteerReason::NoGround, Twist::STOP), "{out:?}");
    }

    #[test]
    fn obstacles_out_of_view_are_remembered_until_passed() {
        let mut pl = planner();
        let g = ground(3.0);
        // A post ahead-left: seen, it stays in the planner's memory as the rover draws level with it.
        let post = block(0.8, 0.85, 0.3, 0.35);
        let at = |x: f32| Some(Pose2D { x_m: x, y_m: 0.0, yaw_rad: 0.0 });
        plan(&mut pl, &post, &g, at(0.0));
        // 0.7 m later the post is beside the front corner, outside the view: a hard left would hit it.
        let out = plan(&mut pl, &[], &g, at(0.7));
        assert!(pl.merged.iter().any(|q| (q[0] - 0.1).abs() < 0.1 && (q[1] - 0.3).abs() < 0.1), "{:?}", pl.merged);
        assert!(out.twist.angular_radps.abs() < 1e-6, "no turning into the remembered post: {out:?}");
        // Driven past it: forgotten.
        plan(&mut pl, &[], &g, at(1.5));
        plan(&mut pl, &[], &g, at(2.0));
        assert!(pl.merged.is_empty(), "{:?}", pl.merged);
        // A remembered point back in view but not seen any more is dropped at once.
        let mut pl = planner();
        plan(&mut pl, &post, &g, at(0.0));
        plan(&mut pl, &[], &g, at(0.0));
        assert!(pl.merged.is_empty(), "the camera sees the post is gone");
    }

    #[test]
    fn a_repeated_frame_does_not_change_what_comes_next() {
        // A simulator that holds an instant re-sends the same frame: the planner must end up where it would have.
        let g = ground(3.0);
        let a = block(1.0, 1.1, -0.3, 0.0);
        let b = block(0.9, 1.0, -0.3, 0.0);
        let pa = Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: 0.0 });
        let pb = Some(Pose2D { x_m: 0.1, y_m: 0.0, yaw_rad: 0.05 });
        let mut once = planner();
        plan(&mut once, &a, &g, pa);
        let want = plan(&mut once, &b, &g, pb);
        let mut twice = planner();
        plan(&mut twice, &a, &g, pa);
        plan(&mut twice, &a, &g, pa);
        assert_eq!(plan(&mut twice, &b, &g, pb), want);
        assert_eq!(once.memory.len(), twice.memory.len());
    }

    #[test]
    fn blind_camera_stops() {
        let mut pl = planner();
        let out = plan(&mut pl, &[], &[], None);
        assert_eq!((out.reason, out.twist), (SteerReason::NoGround, Twist::STOP));
        let few = ground(3.0)[..50].to_vec();
        assert_eq!(plan(&mut pl, &[], &few, None).reason, SteerReason::NoGround);
    }

    #[test]
    fn missing_ground_behind_an_obstacle_is_not_a_drop_off() {
        let mut pl = planner();
        // The ground behind a box ahead is occluded; the box explains it.
        let g: Vec<_> = ground(3.0).into_iter().filter(|q| !(q[0] > 0.7 && q[1].abs() < 0.8)).collect();
        let obs = block(0.7, 0.75, -0.8, 0.8);
        let out = plan(&mut pl, &obs, &g, None);
        assert_ne!(out.reason, SteerReason::NoGround, "{out:?}");
    }

    #[test]
    fn goal_bearing_steers_and_goal_reached_stops() {
        let mut pl = Planner::new(PlannerParams { goal: Some([2.0, 2.0]), ..Default::default() }).unwrap();
        let g = ground(3.0);
        let out = plan(&mut pl, &[], &g, Some(Pose2D::default()));
        assert!(out.twist.angular_radps > 0.0, "goal is to the left: {out:?}");
        assert!((out.goal_bearing_rad - std::f32::consts::FRAC_PI_4).abs() < 1e-5);
        let at = plan(&mut pl, &[], &g, Some(Pose2D { x_m: 1.9, y_m: 2.05, yaw_rad: 0.3 }));
        assert_eq!((at.reason, at.twist), (SteerReason::GoalReached, Twist::STOP));
        // Goal behind: turns towards it without driving away.
        let mut pl = Planner::new(PlannerParams { goal: Some([-3.0, 0.1]), ..Default::default() }).unwrap();
        let back = plan(&mut pl, &[], &g, Some(Pose2D::default()));
        assert!(back.twist.linear_mps.abs() < 1e-6 && back.twist.angular_radps > 0.0, "{back:?}");
    }

    #[test]
    fn hysteresis_keeps_the_previous_gap() {
        let mut pl = planner();
        let g = ground(3.0);
        // A post dead ahead: left and right are equally good.
        let obs = block(1.0, 1.1, -0.05, 0.05);
        let first = plan(&mut pl, &obs, &g, None).heading_rad.unwrap();
        assert!(first.abs() > 0.0);
        // Nudge the post towards the chosen side: a fresh planner now prefers the other side...
        let shift = first.signum() * 0.03;
        let obs2 = block(1.0, 1.1, -0.05 + shift, 0.05 + shift);
        let fresh = plan(&mut planner(), &obs2, &g, None).heading_rad.unwrap();
        assert_eq!(fresh.signum(), -first.signum(), "the nudge alone flips the choice");
        // ...but the planner that already committed keeps its side.
        for _ in 0..5 {
            let h = plan(&mut pl, &obs2, &g, None).heading_rad.unwrap();
            assert_eq!(h.signum(), first.signum(), "stays on the side it chose");
        }
    }

    type Case = (fn(&mut PlannerParams), &'static str);

    #[test]
    fn bad_parameters_are_named() {
        let cases: [Case; 6] = [
            (|p| p.decel_mps2 = 0.0, "decel_mps2"),
            (|p| p.resume_distance_m = 0.0, "resume_distance_m"),
            (|p| p.sector_deg = f32::NAN, "sector_deg"),
            (|p| p.ground.far_m = 0.1, "ground.far_m"),
            (|p| p.hit_points = 0, "hit_points"),
            (|p| p.goal = Some([f32::INFINITY, 0.0]), "goal"),
        ];
        for (f, name) in cases {
            let mut p = PlannerParams::default();
            f(&mut p);
            let e = p.validate().unwrap_err();
            assert_eq!(e.name, name);
            assert!(Planner::new(p).is_err());
        }
        let p: PlannerParams = toml::from_str("max_linear_mps = 0.3\n[ground]\nfar_m = 1.5\n").unwrap();
        assert_eq!((p.max_linear_mps, p.ground.far_m, p.decel_mps2), (0.3, 1.5, 0.8));
    }
}
