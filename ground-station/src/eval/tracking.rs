//! Obstacle tracking scored against the simulator's truth: every obstacle's
//! centre and velocity at every instant (still ones stand, moving ones follow
//! their paths). A confirmed track belongs to the obstacle whose centre is
//! nearest, within the obstacle's own radius plus [`MATCH_M`]; per world:
//!
//! - velocity error (m/s) of the tracks within 3 m of the rover: mean and p95;
//! - moving/stationary label accuracy of tracks at least 5 frames old;
//! - id switches: an obstacle taken over by another track id;
//! - false tracks per minute: confirmed tracks that match no obstacle;
//! - tracking time per frame (measurement and filter).

use std::collections::{HashMap, HashSet};
use std::time::Instant;

use protocol::camera::{Extrinsics, Intrinsics};
use protocol::messages::Pose2D;
use rover_sim::world::{Prim, World};
use serde::Serialize;

use crate::detect_and_plan::cluster_measurements;
use crate::pipeline::Detection;
use crate::planner::PlannerParams;
use crate::tracker::{Measurement, Tracker, TrackerParams};

/// A track matches an obstacle whose centre is within its radius plus this (m).
pub const MATCH_M: f32 = 0.3;
/// Velocity errors count for tracks this close to the rover (m).
pub const NEAR_M: f32 = 3.0;
/// Labels count once a track is this many frames old.
pub const LABEL_AFTER_FRAMES: u32 = 5;

/// Tracking scores of one world and method.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TrackingScores {
    /// Velocity error of matched tracks within `NEAR_M` (m/s), over all frames.
    pub velocity_error_mean_mps: f64,
    pub velocity_error_p95_mps: f64,
    pub velocity_samples: u64,
    /// Tracks at least `LABEL_AFTER_FRAMES` old, per frame: labelled, and labelled right.
    pub labels_scored: u64,
    pub labels_correct: u64,
    /// Of those, on obstacles that were moving: labelled, and labelled right.
    pub moving_labels_scored: u64,
    pub moving_labels_correct: u64,
    pub id_switches: u64,
    /// Confirmed tracks that matched no obstacle while confirmed.
    pub false_tracks: u64,
    pub false_tracks_per_min: f64,
    /// Measuring the clusters and updating the tracks, median per frame (ms).
    pub ms_per_frame: f64,
}

impl TrackingScores {
    /// Share of labels right (1 when none were scored).
    pub fn label_accuracy(&self) -> f64 {
        if self.labels_scored == 0 { 1.0 } else { self.labels_correct as f64 / self.labels_scored as f64 }
    }
}

/// The tracker of one method, with what its tracks scored so far.
pub(super) struct TrackingEval {
    tracker: Tracker,
    params: TrackerParams,
    measurements: Vec<Measurement>,
    last_id: HashMap<usize, u64>,
    false_ids: HashSet<u64>,
    errors: Vec<f64>,
    scores: TrackingScores,
    times: Vec<f64>,
    first_s: Option<f64>,
    last_s: f64,
}

impl TrackingEval {
    pub fn new(params: TrackerParams) -> TrackingEval {
        TrackingEval {
            tracker: Tracker::new(params).expect("default tracker parameters are valid"),
            params,
            measurements: Vec::new(),
            last_id: HashMap::new(),
            false_ids: HashSet::new(),
            errors: Vec::new(),
            scores: TrackingScores::default(),
            times: Vec::new(),
            first_s: None,
            last_s: 0.0,
        }
    }

    /// Tracks one frame's clusters (`odom` is the rover's odometry pose, `start`
    /// the world pose [x, y, yaw] its odometry starts from) and scores the
    /// tracks against the obstacles as they are at `time_s` (`prims`, in the
    /// world's obstacle order).
    #[allow(clippy::too_many_arguments)]
    pub fn frame(&mut self, det: &Detection, time_s: f64, odom: Pose2D, start: [f32; 3], world: &World, prims: &[Prim], mount: &Extrinsics, intr: &Intrinsics, planner: &PlannerParams) {
        let t0 = Instant::now();
        let measured = cluster_measurements(det, odom, mount, intr, &self.params, planner);
        self.measurements.clear();
        self.measurements.extend(measured.iter().flatten());
        self.tracker.update(time_s, &self.measurements);
        self.times.push(t0.elapsed().as_secs_f64() * 1e3);
        self.first_s.get_or_insert(time_s);
        self.last_s = time_s;
        // The odometry frame is the body frame at the start pose.
        let odom_in_world = Pose2D { x_m: start[0], y_m: start[1], yaw_rad: start[2] }.frame();
        let rover = odom_in_world.to_odom([odom.x_m, odom.y_m]);
        // Each obstacle's nearest confirmed track, for id switches.
        let mut owner: HashMap<usize, (f32, u64)> = HashMap::new();
        for t in self.tracker.tracks().iter().filter(|t| t.confirmed) {
            let p = odom_in_world.to_odom(t.position());
            let nearest = prims
                .iter()
                .enumerate()
                .map(|(k, q)| (k, (p[0] - q.cx).hypot(p[1] - q.cy), q.bounding_radius_xy()))
                .filter(|(_, d, r)| *d <= r + MATCH_M)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let Some((k, d, _)) = nearest else {
                self.false_ids.insert(t.id);
                continue;
            };
            if owner.get(&k).is_none_or(|(od, _)| d < *od) {
                owner.insert(k, (d, t.id));
            }
            let truth_v = world.obstacles[k].path.as_ref().map_or([0.0; 2], |path| path.velocity(time_s as f32));
            let v = odom_in_world.rotate_to_odom(t.velocity());
            if (p[0] - rover[0]).hypot(p[1] - rover[1]) <= NEAR_M {
                self.errors.push(((v[0] - truth_v[0]).hypot(v[1] - truth_v[1])) as f64);
            }
            if t.frames >= LABEL_AFTER_FRAMES {
                let truly_moving = truth_v[0].hypot(truth_v[1]) > self.params.moving_speed_mps;
                self.scores.labels_scored += 1;
                self.scores.labels_correct += (t.is_moving() == truly_moving) as u64;
                if truly_moving {
                    self.scores.moving_labels_scored += 1;
                    self.scores.moving_labels_correct += t.is_moving() as u64;
                }
            }
        }
        for (k, (_, id)) in owner {
            if let Some(prev) = self.last_id.insert(k, id) {
                self.scores.id_switches += (prev != id) as u64;
            }
        }
    }

    pub fn finish(mut self) -> TrackingScores {
        let mut s = self.scores;
        s.velocity_samples = self.errors.len() as u64;
        if !self.errors.is_empty() {
            s.velocity_error_mean_mps = self.errors.iter().sum::<f64>() / self.errors.len() as f64;
            self.errors.sort_by(f64::total_cmp);
            s.velocity_error_p95_mps = self.errors[((self.errors.len() - 1) as f64 * 0.95).round() as usize];
        }
        s.false_tracks = self.false_ids.len() as u64;
        let minutes = (self.last_s - self.first_s.unwrap_or(0.0)).max(1e-9) / 60.0;
        s.false_tracks_per_min = s.false_tracks as f64 / minutes;
        s.ms_per_frame = super::scores::median(&mut self.times);
        s
    }
}
