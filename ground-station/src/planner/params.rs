//! Planner parameters ([`PlannerParams`], with the ground check's
//! [`GroundCheckParams`]): their defaults and validation ([`PlannerParamError`]).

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
    /// Extra lateral room kept on each side of the footprint (m): covers the
    /// rover's localisation and control error, and the depth noise at the
    /// obstacle's edge. 10 cm by default; gaps narrower than the footprint plus
    /// twice this are not driven through.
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
    /// Hazards (missing or sunken ground) are remembered until the rover has
    /// driven this far (m): they do not move.
    pub hazard_memory_m: f32,
    /// Aim along a route to the goal round what the local map holds (else straight at the goal).
    pub route: bool,
    /// The local map forgets a cell not seen occupied since the rover drove this far (m).
    pub map_forget_m: f32,
    /// A heading is blocked at the distance of the n-th nearest point in its
    /// corridor (n > 1 ignores single speckle points).
    pub hit_points: usize,
    /// Moving obstacles' paths are predicted this far ahead (s), in steps of
    /// `prediction_step_s`: a heading is closed where the rover could meet one.
    pub prediction_horizon_s: f32,
    pub prediction_step_s: f32,
    /// With no heading open, a moving obstacle that will reach the stopped
    /// rover within this (s) makes it back off (when there is room behind).
    pub yield_ttc_s: f32,
    /// Backing-off speed (m/s); 0 never backs off.
    pub reverse_mps: f32,
    /// Backing off needs this much room behind the footprint, by what the
    /// rover remembers (m); it stops instead.
    pub reverse_room_m: f32,
    pub ground: GroundCheckParams,
}

impl Default for PlannerParams {
    fn default() -> Self {
        PlannerParams {
            footprint_length_m: 0.4,
            footprint_width_m: 0.4,
            margin_m: 0.1,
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
            hazard_memory_m: 3.0,
            route: true,
            map_forget_m: 8.0,
            prediction_horizon_s: 3.0,
            prediction_step_s: 0.1,
            yield_ttc_s: 2.5,
            reverse_mps: 0.25,
            reverse_room_m: 0.3,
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
            ("prediction_step_s", self.prediction_step_s),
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
            ("hazard_memory_m", self.hazard_memory_m),
            ("map_forget_m", self.map_forget_m),
            ("ground.near_m", self.ground.near_m),
            ("prediction_horizon_s", self.prediction_horizon_s),
            ("yield_ttc_s", self.yield_ttc_s),
            ("reverse_mps", self.reverse_mps),
            ("reverse_room_m", self.reverse_room_m),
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
        if self.prediction_horizon_s.max(self.yield_ttc_s) / self.prediction_step_s > 1000.0 {
            return err("prediction_step_s", format!("at most 1000 steps over the horizon, got {} s in steps of {} s", self.prediction_horizon_s.max(self.yield_ttc_s), self.prediction_step_s));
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

    pub(super) fn half_width(&self) -> f32 {
        self.footprint_width_m / 2.0 + self.margin_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::Planner;

    type Case = (fn(&mut PlannerParams), &'static str);

    #[test]
    fn bad_parameters_are_named() {
        let cases: [Case; 9] = [
            (|p| p.decel_mps2 = 0.0, "decel_mps2"),
            (|p| p.resume_distance_m = 0.0, "resume_distance_m"),
            (|p| p.sector_deg = f32::NAN, "sector_deg"),
            (|p| p.ground.far_m = 0.1, "ground.far_m"),
            (|p| p.hit_points = 0, "hit_points"),
            (|p| p.goal = Some([f32::INFINITY, 0.0]), "goal"),
            (|p| p.prediction_step_s = 0.0, "prediction_step_s"),
            (|p| p.prediction_step_s = 1e-4, "prediction_step_s"),
            (|p| p.reverse_mps = -0.2, "reverse_mps"),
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
