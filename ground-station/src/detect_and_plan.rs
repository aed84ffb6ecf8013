//! [`DetectAndPlan`]: the station's per-frame processor. Decodes the frame's
//! depth, deprojects it, moves the points into the rover frame, runs the
//! detection pipeline (zone-wise ground by default), tracks the obstacles in
//! the odometry frame, and plans: still obstacles as points (remembered once
//! out of view), confirmed moving tracks by their predicted paths.

use std::sync::Arc;
use std::time::Instant;

use protocol::camera::{deproject, DepthImage, Extrinsics, Intrinsics, RangeLimits};
use protocol::config::ConfigError;
use protocol::depth_codec::{decode_frame_into, decode_points, DepthDecoder};
use protocol::messages::{CloudFrame, CodecId, Pose2D};
use serde::{Deserialize, Serialize};

use crate::pipeline::obstacles::Obstacle;
use crate::pipeline::{Detection, GroundSurface, Pipeline, PipelineError, PipelineParams};
use crate::planner::{height_above_ground, MovingObstacle, Plan, PlanInput, Planner, PlannerParamError, PlannerParams};
use crate::processor::{Decision, FrameContext, FrameProcessor, ProcessError};
use crate::tracker::{Measurement, Tracker, TrackerParams};
use crate::view::{DepthThumb, FrameView, StageMs, ViewCamera, ViewMover, ViewObstacle, ViewPlan, ViewPoints, ViewPose};

/// Clusters with a point within this of the image's left or right side are
/// cut by it (rad, about 3°).
const EDGE_BAND_RAD: f32 = 0.05;

/// A cut cluster's depth is measured over its points this near its inner
/// edge, across the line of sight (m).
const EDGE_DEPTH_BAND_M: f32 = 0.05;

/// A cut cluster's points have to lie within this many times `cut_radius_m`
/// of the centre guessed for it.
const CUT_FIT: f32 = 1.5;

/// A cluster is measured as a box when it fits the L-shape's rectangle with
/// less than this share of its mean squared misfit to a round body.
const BOX_FIT_MARGIN: f32 = 0.5;

/// A cluster with a nearer obstacle (by this much, m) beside it or in front
/// of it, in bearing, is partly hidden, and is not measured.
const OCCLUDER_MARGIN_M: f32 = 0.15;

/// The nearest obstacle point's range (from the camera, m) in each bearing
/// bin: what hides what behind it.
struct NearestByBearing {
    /// Bearing of bin 0's lower edge (rad, body frame).
    start_rad: f32,
    nearest_m: Vec<f32>,
}

impl NearestByBearing {
    const BIN_RAD: f32 = 0.01;
    /// Bins either side of a cluster that count as beside it.
    const BESIDE_BINS: usize = 3;

    fn new(points: &[[f32; 3]], mount: &Extrinsics) -> NearestByBearing {
        let start_rad = mount.yaw_rad - std::f32::consts::PI;
        let mut sight = NearestByBearing { start_rad, nearest_m: vec![f32::INFINITY; (2.0 * std::f32::consts::PI / Self::BIN_RAD) as usize + 1] };
        for q in points {
            let (dx, dy) = (q[0] - mount.x_m, q[1] - mount.y_m);
            let i = sight.bin(dy.atan2(dx));
            sight.nearest_m[i] = sight.nearest_m[i].min(dx.hypot(dy));
        }
        sight
    }

    fn bin(&self, bearing_rad: f32) -> usize {
        let b = (bearing_rad - self.start_rad).rem_euclid(2.0 * std::f32::consts::PI);
        ((b / Self::BIN_RAD) as usize).min(self.nearest_m.len().saturating_sub(1))
    }

    /// Whether anything nearer than `range_m` lies in bearings `lo..=hi`
    /// (relative to the camera's axis) or just beside them.
    fn hidden(&self, lo: f32, hi: f32, range_m: f32) -> bool {
        let yaw = self.start_rad + std::f32::consts::PI;
        let (a, b) = (self.bin(lo + yaw).saturating_sub(Self::BESIDE_BINS), self.bin(hi + yaw) + Self::BESIDE_BINS);
        self.nearest_m[a.min(self.nearest_m.len())..(b + 1).min(self.nearest_m.len())].iter().any(|&r| r < range_m)
    }
}

/// What the tracker measures of each of a detection's clusters (`det.clusters`
/// order), in the odometry frame at `pose`: the body's centre (see the
/// comment in the body; not the mean of the seen points, which moves with the
/// view) and the radius round it that holds 90 % of them. None for a cluster
/// the planner would not act on (fewer than `planner.hit_points` points in
/// its height band above the ground), one outside the tracker's
/// `min_radius_m..=max_radius_m` (a pole, a wall seen in part), one spread
/// along the line of sight (`max_depth_spread_ratio`: flying pixels, a face
/// seen edge-on), one cut by both sides of the image, or one with a nearer
/// obstacle in front of it or just beside it in bearing: what is seen of
/// those is not where the body is. A cluster cut by one side (`mount` and
/// `intr` say where the sides are) is measured from its inner edge, as a body
/// of `cut_radius_m` ([`Measurement::cut`]), unless it is a sliver or does
/// not fit such a body.
pub fn cluster_measurements(det: &Detection, pose: Pose2D, mount: &Extrinsics, intr: &Intrinsics, tracker: &TrackerParams, planner: &PlannerParams) -> Vec<Option<Measurement>> {
    let body = pose.frame();
    let (left, right) = ((intr.ppx / intr.fx).atan() - EDGE_BAND_RAD, -((intr.width as f32 - intr.ppx) / intr.fx).atan() + EDGE_BAND_RAD);
    let (mut dist, mut flat) = (Vec::new(), Vec::new());
    let sight = NearestByBearing::new(&det.obstacle_cloud, mount);
    det.clusters
        .iter()
        .map(|cluster| {
            let points = || cluster.iter().map(|&i| det.obstacle_cloud[i as usize]);
            let in_band = points()
                .filter(|q| {
                    let h = height_above_ground(&det.ground, q, planner.ground.max_plane_offset_m);
                    h >= planner.min_obstacle_height_m && h <= planner.max_obstacle_height_m
                })
                .count();
            if cluster.is_empty() || in_band < planner.hit_points {
                return None;
            }
            let (mut b_lo, mut b_hi, mut nearest_m) = (f32::MAX, f32::MIN, f32::MAX);
            for q in points() {
                let b = (q[1] - mount.y_m).atan2(q[0] - mount.x_m) - mount.yaw_rad;
                (b_lo, b_hi) = (b_lo.min(b), b_hi.max(b));
                nearest_m = nearest_m.min((q[1] - mount.y_m).hypot(q[0] - mount.x_m));
            }
            // Cut by the image's left side (+1) or its right (-1); by both, it is bigger than the view.
            let cut_side = match (b_hi > left, b_lo < right) {
                (true, true) => return None,
                (true, false) => 1.0f32,
                (false, true) => -1.0,
                (false, false) => 0.0,
            };
            if sight.hidden(b_lo, b_hi, nearest_m - OCCLUDER_MARGIN_M) {
                return None;
            }
            let n = cluster.len() as f32;
            let centre = points().fold([0.0f32; 2], |a, q| [a[0] + q[0] / n, a[1] + q[1] / n]);
            // Spread along the line of sight (u) and across it (w), round the centre.
            let ray = [centre[0] - mount.x_m, centre[1] - mount.y_m];
            let len = ray[0].hypot(ray[1]).max(1e-6);
            let (du, dw) = ([ray[0] / len, ray[1] / len], [-ray[1] / len, ray[0] / len]);
            let (mut su, mut sw) = (0.0f32, 0.0f32);
            for q in points() {
                let e = [q[0] - centre[0], q[1] - centre[1]];
                su += (e[0] * du[0] + e[1] * du[1]).powi(2);
                sw += (e[0] * dw[0] + e[1] * dw[1]).powi(2);
            }
            // (A cut body's seen part is narrow across by nature: it has to be
            // `min_radius_m` wide instead, which a streak of flying pixels is not.)
            if cut_side == 0.0 && su > tracker.max_depth_spread_ratio.powi(2) * sw {
                return None;
            }
            // The centre of a round body: across the line of sight, halfway
            // between the sides; along it, half the width behind the nearest
            // point. Exact for a round body (and for a square one straight
            // ahead), so it stays put as the view turns and the side seen
            // changes (the mean of the points sits on the seen side and moves
            // with it). Quantiles, not extremes, so a stray pixel does not
            // move it. A box is fitted below.
            let quantile = |buf: &mut Vec<f32>, q: f32| {
                let k = ((buf.len() - 1) as f32 * q).round() as usize;
                *buf.select_nth_unstable_by(k, f32::total_cmp).1
            };
            // The point `u` along the line of sight and `w` across it, from the camera.
            let at = |u: f32, w: f32| [mount.x_m + u * du[0] + w * dw[0], mount.y_m + u * du[1] + w * dw[1]];
            // The mean depth of the points within `band` of `w` across; None without any.
            let mean_depth_within = |w: f32, band: f32| {
                let (mut sum, mut n) = (0.0f32, 0usize);
                for q in points() {
                    let (qx, qy) = (q[0] - mount.x_m, q[1] - mount.y_m);
                    if (qx * dw[0] + qy * dw[1] - w).abs() <= band {
                        sum += qx * du[0] + qy * du[1];
                        n += 1;
                    }
                }
                (n > 0).then(|| sum / n as f32)
            };
            // The radius round `centre` that holds 90 % of the points.
            let radius_round = |dist: &mut Vec<f32>, centre: [f32; 2]| {
                dist.clear();
                dist.extend(points().map(|q| (q[0] - centre[0]).hypot(q[1] - centre[1])));
                quantile(dist, 0.9)
            };
            dist.clear();
            dist.extend(points().map(|q| (q[0] - mount.x_m) * dw[0] + (q[1] - mount.y_m) * dw[1]));
            let (w_lo, w_hi) = (quantile(&mut dist, 0.02), quantile(&mut dist, 0.98));
            if cut_side != 0.0 {
                // Cut: its inner side is its own edge, the other the image's,
                // which slides over the body as the view turns. So the centre
                // is taken from the inner edge only: a `cut_radius_m` body's
                // radius in from it, at the depth of its outline there (where
                // a round body's outline is, its centre's depth is too). The
                // outline's depth is the mean of the points within
                // `EDGE_DEPTH_BAND_M` of it across, less the bias of that mean
                // for such a body, whose surface turns away from the outline
                // as sqrt(2 r δ) a distance δ in.
                let r = tracker.cut_radius_m;
                let edge = if cut_side > 0.0 { w_lo } else { w_hi };
                let band_bias = 2.0 / 3.0 * (2.0 * r * EDGE_DEPTH_BAND_M).sqrt();
                let centre = at(mean_depth_within(edge, EDGE_DEPTH_BAND_M)? + band_bias, edge + cut_side * r);
                // What is seen has to fit the guessed body (a tenth of the points
                // may stray): a longer body, or a box whose corner is not where a
                // round body's outline would be, is not where the guess puts it.
                let radius_m = radius_round(&mut dist, centre).max(r);
                return (radius_m <= (CUT_FIT * r).min(tracker.max_radius_m) && w_hi - w_lo >= 2.0 * tracker.min_radius_m)
                    .then(|| Measurement { xy: body.to_odom(centre), radius_m, cut: true });
            }
            // The nearest point: the mean depth of the middle third across
            // (averaging the depth noise out, where a round or a corner-on
            // body comes nearest).
            let (half_width, w_mid) = (0.5 * (w_hi - w_lo), 0.5 * (w_lo + w_hi));
            let round = at(mean_depth_within(w_mid, half_width / 3.0)? + half_width, w_mid);
            // A box is not where a round body with its outline would be: seen
            // off the line of sight, its centre lies behind its near face
            // along the face's normal. The rectangle gives the centre where
            // the points fit it clearly better than the circle (by
            // `BOX_FIT_MARGIN`: under depth noise a round body's arc fits a
            // rectangle nearly as well, and a centre that flips between the
            // two would jump).
            flat.clear();
            flat.extend(points().map(|q| [q[0], q[1]]));
            let round_residual = flat.iter().map(|q| ((q[0] - round[0]).hypot(q[1] - round[1]) - half_width).powi(2)).sum::<f32>() / flat.len() as f32;
            let centre = match crate::l_shape::fit(&flat, [mount.x_m, mount.y_m]) {
                Some(r) if r.residual_m2 < BOX_FIT_MARGIN * round_residual => r.centre,
                _ => round,
            };
            let radius_m = radius_round(&mut dist, centre);
            (radius_m >= tracker.min_radius_m && radius_m <= tracker.max_radius_m).then(|| Measurement { xy: body.to_odom(centre), radius_m, cut: false })
        })
        .collect()
}

/// Settings of [`DetectAndPlan`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectAndPlanConfig {
    /// Depths kept when deprojecting (m).
    pub range: RangeLimits,
    /// Station-side decimation when deprojecting (1 = every pixel the rover sent).
    pub decimation: u32,
    pub pipeline: PipelineParams,
    pub planner: PlannerParams,
    pub tracker: TrackerParams,
    /// Plan with this latency (s) instead of the measured one. The lock-step
    /// simulator sets it to its frame period so decisions do not depend on
    /// host timing; leave `None` on a real rover.
    pub fixed_latency_s: Option<f32>,
}

impl Default for DetectAndPlanConfig {
    fn default() -> Self {
        DetectAndPlanConfig {
            range: RangeLimits::default(),
            decimation: 1,
            pipeline: PipelineParams::default(),
            planner: PlannerParams::default(),
            tracker: TrackerParams::default(),
            fixed_latency_s: None,
        }
    }
}

impl From<PipelineError> for ConfigError {
    fn from(e: PipelineError) -> Self {
        match e {
            PipelineError::Param { name, problem } => ConfigError::new(name, problem).within("pipeline"),
            other => ConfigError::new("pipeline", other.to_string()),
        }
    }
}

impl From<PlannerParamError> for ConfigError {
    fn from(e: PlannerParamError) -> Self {
        ConfigError::new(e.name, e.problem).within("planner")
    }
}

impl DetectAndPlanConfig {
    /// Checks every value; keys are relative to the `[processor]` table.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.pipeline.validate()?;
        self.planner.validate()?;
        self.tracker.validate().map_err(|e| ConfigError::new(e.name.trim_start_matches("tracker."), e.problem).within("tracker"))?;
        protocol::config::in_range("decimation", self.decimation, 1, 16)?;
        if !(self.range.min_m >= 0.0 && self.range.max_m > self.range.min_m && self.range.max_m.is_finite()) {
            return Err(ConfigError::new("range", format!("{}..{} m is not a valid interval", self.range.min_m, self.range.max_m)));
        }
        if let Some(l) = self.fixed_latency_s {
            if !(l.is_finite() && l >= 0.0) {
                return Err(ConfigError::new("fixed_latency_s", format!("must be >= 0 (got {l})")));
            }
        }
        Ok(())
    }
}

/// One obstacle the station reports: the cluster's summary and its track.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReportedObstacle {
    /// In the rover frame.
    #[serde(flatten)]
    pub obstacle: Obstacle,
    /// The track it belongs to (0: not tracked, as without odometry or when too large to be one thing).
    pub track_id: u64,
    /// Velocity over the ground in rover-frame axes (m/s), and its one-sigma speed uncertainty.
    pub velocity_mps: [f32; 2],
    pub speed_sigma_mps: f32,
    /// Its track is confirmed (k of n frames) and labelled moving.
    pub confirmed: bool,
    pub moving: bool,
}

/// What the last frame gave, for displays and logs.
#[derive(Debug, Clone, Default)]
pub struct FrameReport {
    pub frame_sequence: u64,
    pub points: usize,
    pub plan: Option<Plan>,
    /// Obstacles in the rover frame, with their tracks.
    pub obstacles: Vec<ReportedObstacle>,
    /// The moving tracks the planner was given (rover frame), those out of view included.
    pub moving: Vec<MovingObstacle>,
    /// Time the tracker took (ms).
    pub tracking_ms: f64,
    pub plane: Option<[f32; 4]>,
    pub ground: GroundSurface,
    pub pipeline_ms: f64,
    pub total_ms: f32,
}

/// What makes two frames the same input: everything the processor reads but
/// the sequence number (a re-send's is new), the payload by its checksum.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FrameKey {
    source_us: u64,
    odometry: Option<Pose2D>,
    codec: CodecId,
    size: (u32, u32),
    intrinsics: Intrinsics,
    mount: Extrinsics,
    depth_unit_m: f32,
    payload_crc: u32,
}

/// Decode → deproject → rover frame → pipeline → planner. One per rover;
/// keeps its buffers and the planner's hysteresis between frames.
pub struct DetectAndPlan {
    cfg: DetectAndPlanConfig,
    pipeline: Pipeline,
    planner: Planner,
    /// Depth decoder (its scratch) and the decoded image, reused frame to frame.
    decoder: DepthDecoder,
    depth: DepthImage,
    points: Vec<[f32; 3]>,
    obstacle_points: Vec<[f32; 3]>,
    tracker: Tracker,
    measurements: Vec<Measurement>,
    report: FrameReport,
    /// The last frame to show; [`FrameProcessor::process`] hands it out.
    view: Arc<FrameView>,
    /// The last frame planned: the same frame again (a lock-step re-send)
    /// gets the same plan, without running the stateful stages (memory,
    /// hysteresis) a second time on it.
    last_frame: Option<FrameKey>,
}

impl DetectAndPlan {
    pub fn new(cfg: DetectAndPlanConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(DetectAndPlan {
            planner: Planner::new(cfg.planner)?,
            cfg,
            pipeline: Pipeline::new(cfg.pipeline)?,
            decoder: DepthDecoder::new(),
            depth: DepthImage { width: 0, height: 0, depth_unit_m: 0.0, data: Vec::new() },
            points: Vec::new(),
            obstacle_points: Vec::new(),
            tracker: Tracker::new(cfg.tracker).map_err(|e| ConfigError::new(e.name, e.problem))?,
            measurements: Vec::new(),
            report: FrameReport::default(),
            view: Arc::new(FrameView::default()),
            last_frame: None,
        })
    }

    /// The tracker, with its live tracks (odometry frame).
    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// The last frame's details.
    pub fn report(&self) -> &FrameReport {
        &self.report
    }

    /// Processes one frame into a plan (the [`FrameProcessor`] impl wraps this).
    pub fn plan_frame(&mut self, frame: &CloudFrame, ctx: &FrameContext) -> Result<Plan, ProcessError> {
        let t0 = Instant::now();
        let this_frame = FrameKey {
            source_us: frame.source_us,
            odometry: frame.odometry,
            codec: frame.codec,
            size: (frame.width, frame.height),
            intrinsics: frame.intrinsics,
            mount: ctx.hello.extrinsics,
            depth_unit_m: ctx.hello.depth_unit_m,
            payload_crc: crc32fast::hash(&frame.payload),
        };
        if self.last_frame == Some(this_frame) {
            if let Some(plan) = &self.report.plan {
                return Ok(plan.clone());
            }
        }
        let bad = |detail: String| ProcessError::BadFrame { sequence: frame.sequence, detail };
        match frame.codec {
            // Unorganized points travel in the camera frame, like a deprojected image.
            CodecId::QuantizedPoints => {
                self.points = decode_points(&frame.payload).map_err(|e| bad(e.to_string()))?;
            }
            _ => {
                decode_frame_into(&mut self.decoder, frame, ctx.hello.depth_unit_m, &mut self.depth)
                    .map_err(|e| bad(e.to_string()))?;
                deproject(&self.depth, &frame.intrinsics, self.cfg.range, self.cfg.decimation, &mut self.points)
                    .map_err(|e| bad(e.to_string()))?;
            }
        }
        ctx.hello.extrinsics.to_rover_frame(&mut self.points);
        let det = if self.points.is_empty() {
            // A blind frame: no points is what the planner must see (it stops), not an error.
            Detection::default()
        } else {
            self.pipeline.run(&self.points).map_err(|e| ProcessError::Pipeline(e.to_string()))?
        };
        let t_track = Instant::now();
        let (obstacles, moving) = self.track(&det, frame, &ctx.hello.extrinsics);
        let view_points = ViewPoints::of(&det);
        let tracking_ms = t_track.elapsed().as_secs_f64() * 1e3;
        let latency_s = self.cfg.fixed_latency_s.unwrap_or(ctx.latency_s);
        let plan = self.planner.plan(&PlanInput {
            obstacle_points: &self.obstacle_points,
            hazard_points: &det.hazard_cloud,
            cloud: &self.points,
            ground: &det.ground,
            pose: frame.odometry,
            latency_s,
            moving: &moving,
        });
        self.report = FrameReport {
            frame_sequence: frame.sequence,
            points: self.points.len(),
            plan: Some(plan.clone()),
            plane: det.plane,
            ground: det.ground,
            pipeline_ms: det.timings.total,
            obstacles,
            moving,
            tracking_ms,
            total_ms: t0.elapsed().as_secs_f32() * 1e3,
        };
        let depth = (frame.codec != CodecId::QuantizedPoints).then(|| DepthThumb::of(&self.depth, self.cfg.range.max_m));
        self.last_frame = Some(this_frame);
        self.view = Arc::new(FrameView {
            sequence: frame.sequence,
            source_us: frame.source_us,
            width: frame.width,
            height: frame.height,
            pose: frame.odometry.map(ViewPose::from),
            goal: self.planner.params().goal,
            camera: Some(ViewCamera::from(&ctx.hello.extrinsics)),
            plane: det.plane,
            points: view_points,
            obstacles: self.report.obstacles.iter().map(ViewObstacle::from).collect(),
            moving: self.report.moving.iter().map(ViewMover::from).collect(),
            plan: Some(ViewPlan::from(&plan)),
            depth,
            stage_ms: StageMs { pipeline: det.timings.total, tracking: tracking_ms, total: t0.elapsed().as_secs_f64() * 1e3 },
        });
        Ok(plan)
    }

    /// Tracks the frame's clusters in the odometry frame; fills
    /// `obstacle_points` with the points of all but the confirmed moving ones,
    /// which go to the planner as predicted paths instead (with the moving
    /// tracks not seen this frame, by their prediction). Without odometry
    /// nothing is tracked: every obstacle is planned as still.
    fn track(&mut self, det: &Detection, frame: &CloudFrame, mount: &Extrinsics) -> (Vec<ReportedObstacle>, Vec<MovingObstacle>) {
        self.obstacle_points.clear();
        for c in &det.oversized {
            self.obstacle_points.extend(c.iter().map(|&i| det.obstacle_cloud[i as usize]));
        }
        let untracked = |o: &Obstacle| ReportedObstacle { obstacle: o.clone(), track_id: 0, velocity_mps: [0.0; 2], speed_sigma_mps: 0.0, confirmed: false, moving: false };
        let Some(pose) = frame.odometry else {
            for c in &det.clusters {
                self.obstacle_points.extend(c.iter().map(|&i| det.obstacle_cloud[i as usize]));
            }
            return (det.obstacles.iter().map(untracked).collect(), Vec::new());
        };
        let to_rover = |p: [f32; 2]| pose.to_body(p);
        let rotate_to_rover = |v: [f32; 2]| pose.rotate_to_body(v);
        let (oversized, clustered) = det.obstacles.split_at(det.oversized.len().min(det.obstacles.len()));
        let measured = cluster_measurements(det, pose, mount, &frame.intrinsics, &self.cfg.tracker, &self.cfg.planner);
        self.measurements.clear();
        self.measurements.extend(measured.iter().flatten());
        let time_s = frame.source_us as f64 * 1e-6;
        let ids = self.tracker.update(time_s, &self.measurements).to_vec();
        let mut next = ids.iter();
        let mut reported: Vec<ReportedObstacle> = oversized.iter().map(untracked).collect();
        let mut moving_ids = Vec::new();
        for ((o, cluster), m) in clustered.iter().zip(&det.clusters).zip(&measured) {
            let id = if m.is_some() { next.next().copied().unwrap_or(0) } else { 0 };
            let track = self.tracker.tracks().iter().find(|t| t.id == id);
            let mut rep = untracked(o);
            if let Some(t) = track {
                rep.track_id = t.id;
                rep.velocity_mps = rotate_to_rover(t.velocity());
                rep.speed_sigma_mps = t.speed_sigma();
                rep.confirmed = t.confirmed;
                rep.moving = t.confirmed && t.is_moving();
            }
            if rep.moving {
                moving_ids.push(rep.track_id);
            }
            // A body cut by the image's side is planned by its prediction and by what is
            // seen of it: its centre is a guess.
            if !rep.moving || m.is_some_and(|m| m.cut) {
                self.obstacle_points.extend(cluster.iter().map(|&i| det.obstacle_cloud[i as usize]));
            }
            reported.push(rep);
        }
        // Every confirmed moving track, seen this frame or not (occluded, or out of
        // the view); and still ones that may set off again the way they went.
        let resume_s = self.cfg.tracker.resume_within_s;
        let moving = self
            .tracker
            .tracks()
            .iter()
            .filter(|t| t.confirmed)
            .filter_map(|t| {
                let velocity = if t.is_moving() && (moving_ids.contains(&t.id) || t.last_seen_s < time_s) {
                    t.velocity()
                } else {
                    t.may_resume(time_s, resume_s)?
                };
                Some(MovingObstacle { track_id: t.id, position: to_rover(t.position()), velocity: rotate_to_rover(velocity), radius_m: t.radius_m })
            })
            .collect();
        (reported, moving)
    }
}

impl FrameProcessor for DetectAndPlan {
    fn process(&mut self, frame: &CloudFrame, ctx: &FrameContext) -> Result<Decision, ProcessError> {
        let t0 = Instant::now();
        let plan = self.plan_frame(frame, ctx)?;
        Ok(Decision {
            twist: plan.twist,
            reason: plan.reason,
            obstacles: self.report.obstacles.len(),
            processing_ms: t0.elapsed().as_secs_f32() * 1e3,
            view: Some(self.view.clone()),
        })
    }

    fn set_goal(&mut self, goal: Option<[f32; 2]>) -> bool {
        self.planner.set_goal(goal);
        // The next frame is planned afresh, even a re-send.
        self.last_frame = None;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::camera::{DepthImage, Extrinsics, Intrinsics};
    use protocol::depth_codec::encode;
    use protocol::messages::{Hello, Pose2D, SteerReason, PROTOCOL_VERSION};

    fn hello(intr: Intrinsics) -> Hello {
        Hello {
            protocol_version: PROTOCOL_VERSION,
            rover_id: "r1".into(),
            camera_model: "test".into(),
            intrinsics: intr,
            extrinsics: Extrinsics::default(),
            depth_unit_m: 0.001,
            codecs: vec![CodecId::Raw16],
        }
    }

    /// Depth of a flat floor seen by a camera on the default mount, with an
    /// optional wall across the way `wall_x` metres ahead of the rover centre.
    fn scene(intr: &Intrinsics, wall_x: Option<f32>) -> DepthImage {
        let ex = Extrinsics::default();
        let (r, t) = ex.camera_to_rover();
        let mut data = vec![0u16; intr.pixels()];
        for v in 0..intr.height {
            for u in 0..intr.width {
                let c = [(u as f32 - intr.ppx) / intr.fx, (v as f32 - intr.ppy) / intr.fy, 1.0];
                let d: Vec<f32> = (0..3).map(|i| r[i][0] * c[0] + r[i][1] * c[1] + r[i][2] * c[2]).collect();
                let mut z = f32::INFINITY;
                if d[2] < 0.0 {
                    z = -t[2] / d[2];
                }
                if let Some(wx) = wall_x {
                    if d[0] > 0.0 {
                        let zw = (wx - t[0]) / d[0];
                        if zw < z && t[2] + zw * d[2] < 1.0 {
                            z = zw;
                        }
                    }
                }
                if z < 6.0 {
                    data[(v * intr.width + u) as usize] = (z * 1000.0).round() as u16;
                }
            }
        }
        DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data }
    }

    fn frame(img: &DepthImage, intr: Intrinsics, codec: CodecId) -> CloudFrame {
        let mut payload = Vec::new();
        encode(codec, img, &mut payload).unwrap();
        CloudFrame {
            sequence: 1,
            capture_us: 0,
            source_us: 0,
            sent_us: 0,
            codec,
            width: intr.width,
            height: intr.height,
            intrinsics: intr,
            odometry: Some(Pose2D::default()),
            payload,
        }
    }

    fn small() -> Intrinsics {
        Intrinsics::from_fov(212, 120, 87f32.to_radians(), 58f32.to_radians())
    }

    /// A re-sent frame (same instant, pose and payload, new sequence) leaves the
    /// processor as it was: what follows is planned as if it had come once.
    #[test]
    fn the_same_frame_twice_changes_nothing() {
        let intr = small();
        let ctx = FrameContext { hello: hello(intr), latency_s: 0.1 };
        let frames: Vec<CloudFrame> = [None, Some(2.5), Some(1.5), Some(1.2)]
            .iter()
            .enumerate()
            .map(|(i, wall)| {
                let mut f = frame(&scene(&intr, *wall), intr, CodecId::Raw16);
                f.sequence = i as u64 + 1;
                f.source_us = i as u64 * 66_000;
                f.odometry = Some(Pose2D { x_m: i as f32 * 0.03, ..Pose2D::default() });
                f
            })
            .collect();
        let run = |order: &[usize]| {
            let mut p = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
            order.iter().map(|&i| p.process(&frames[i], &ctx).unwrap()).map(|d| (d.twist, d.reason)).collect::<Vec<_>>()
        };
        let once = run(&[0, 1, 2, 3]);
        let twice = run(&[0, 1, 1, 1, 2, 2, 3]);
        assert_eq!(twice, [once[0], once[1], once[1], once[1], once[2], once[2], once[3]]);
    }

    #[test]
    fn open_floor_drives_and_a_wall_ahead_blocks() {
        let intr = small();
        let ctx = FrameContext { hello: hello(intr), latency_s: 0.1 };
        let mut p = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
        let d = p.process(&frame(&scene(&intr, None), intr, CodecId::Raw16), &ctx).unwrap();
        assert_eq!(d.reason, SteerReason::Clear, "{d:?} {:?}", p.report());
        assert!(d.twist.linear_mps > 0.3);
        let GroundSurface::Zones(zones) = &p.report().ground else { panic!("zone-wise ground by default") };
        assert!(zones.ground_zones() >= 6, "{zones:?}");
        assert!(zones.height(&[1.0, 0.0, 0.0]).abs() < 0.02, "ground is z = 0 in the rover frame");
        // A wall 0.35 m from the front: slow down to be able to stop short of it.
        let mut p = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
        let d = p.process(&frame(&scene(&intr, Some(0.55)), intr, CodecId::DepthLossless), &ctx).unwrap();
        assert_eq!(d.reason, SteerReason::Obstacle, "{d:?}");
        assert!(d.twist.linear_mps > 0.0 && d.twist.linear_mps < 0.48, "{d:?}");
        // 0.18 m from the front: blocked, turn in place.
        let mut p = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
        let d = p.process(&frame(&scene(&intr, Some(0.38)), intr, CodecId::DepthLossless), &ctx).unwrap();
        assert_eq!(d.reason, SteerReason::Blocked, "{d:?} {:?}", p.report().plan);
        assert_eq!(d.twist.linear_mps, 0.0);
        assert!(d.obstacles >= 1);
    }

    #[test]
    fn blind_frame_stops_and_bad_payload_is_an_error() {
        let intr = small();
        let ctx = FrameContext { hello: hello(intr), latency_s: 0.1 };
        let mut p = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
        let blind = DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data: vec![0; intr.pixels()] };
        let d = p.process(&frame(&blind, intr, CodecId::Raw16), &ctx).unwrap();
        assert_eq!((d.reason, d.twist.linear_mps), (SteerReason::NoGround, 0.0));
        let mut f = frame(&blind, intr, CodecId::Raw16);
        f.payload.truncate(10);
        let e = p.process(&f, &ctx).unwrap_err();
        assert!(matches!(e, ProcessError::BadFrame { sequence: 1, .. }), "{e}");
    }

    #[test]
    fn reused_decoder_gives_decode_frame_errors_and_recovers() {
        use protocol::depth_codec::decode_frame;
        let intr = small();
        let ctx = FrameContext { hello: hello(intr), latency_s: 0.1 };
        let good = frame(&scene(&intr, None), intr, CodecId::DepthLossless);
        let mut truncated = good.clone();
        truncated.payload.truncate(truncated.payload.len() / 2);
        let mut wrong_size = good.clone();
        wrong_size.width -= 1;
        let mut wrong_codec = good.clone();
        wrong_codec.codec = CodecId::Raw16;
        let mut p = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
        let first = p.process(&good, &ctx).unwrap();
        for f in [&truncated, &wrong_size, &wrong_codec] {
            let want = decode_frame(f, ctx.hello.depth_unit_m).unwrap_err().to_string();
            match p.process(f, &ctx) {
                Err(ProcessError::BadFrame { sequence: 1, detail }) => assert_eq!(detail, want),
                other => panic!("expected BadFrame({want}), got {other:?}"),
            }
        }
        let mut bad_unit = ctx.clone();
        bad_unit.hello.depth_unit_m = f32::NAN;
        let want = decode_frame(&good, f32::NAN).unwrap_err().to_string();
        assert!(matches!(p.process(&good, &bad_unit), Err(ProcessError::BadFrame { detail, .. }) if detail == want));
        // After errors, and after a frame of another size, a good frame decodes as before.
        let big = Intrinsics::from_fov(424, 240, 87f32.to_radians(), 58f32.to_radians());
        let ctx_big = FrameContext { hello: hello(big), latency_s: 0.1 };
        p.process(&frame(&scene(&big, None), big, CodecId::Raw16), &ctx_big).unwrap();
        let points_big = p.report().points;
        let again = p.process(&good, &ctx).unwrap();
        assert_eq!((again.twist, again.reason), (first.twist, first.reason));
        let mut fresh = DetectAndPlan::new(DetectAndPlanConfig::default()).unwrap();
        fresh.process(&good, &ctx).unwrap();
        assert_eq!(p.report().points, fresh.report().points);
        assert!(points_big > p.report().points);
    }

    #[test]
    fn bad_config_is_rejected() {
        let c = DetectAndPlanConfig { decimation: 0, ..Default::default() };
        assert!(DetectAndPlan::new(c).is_err());
        let mut c = DetectAndPlanConfig::default();
        c.planner.decel_mps2 = -1.0;
        assert!(DetectAndPlan::new(c).err().unwrap().key.starts_with("planner."));
    }

    /// What a depth camera at the default mount sees of 2-D outlines (circles
    /// as `(centre, radius)`, and closed polygons), one ray every 5 mrad, at
    /// heights 0.1–0.5 m: the nearest hit per ray, as a detection with one
    /// cluster per outline (empty where it was not hit).
    fn seen(circles: &[([f32; 2], f32)], polygons: &[Vec<[f32; 2]>]) -> Detection {
        let cam = [Extrinsics::default().x_m, Extrinsics::default().y_m];
        let mut det = Detection::default();
        let mut clusters: Vec<Vec<u32>> = vec![Vec::new(); circles.len() + polygons.len()];
        // Only what the camera sees: its view is `measure`'s 848×480 D435's.
        let intr = Intrinsics::d435_848x480();
        let view = -((intr.width as f32 - intr.ppx) / intr.fx).atan()..=(intr.ppx / intr.fx).atan();
        for k in -300..=300 {
            let b = k as f32 * 0.005;
            if !view.contains(&b) {
                continue;
            }
            let d = [b.cos(), b.sin()];
            let mut best: Option<(f32, usize)> = None;
            for (i, (c, r)) in circles.iter().enumerate() {
                let o = [cam[0] - c[0], cam[1] - c[1]];
                let pb = o[0] * d[0] + o[1] * d[1];
                let disc = pb * pb - (o[0] * o[0] + o[1] * o[1] - r * r);
                let t = -pb - disc.max(0.0).sqrt();
                if disc >= 0.0 && t > 0.0 && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, i));
                }
            }
            for (j, poly) in polygons.iter().enumerate() {
                for e in 0..poly.len() {
                    let (a, c) = (poly[e], poly[(e + 1) % poly.len()]);
                    let (ex, ey) = (c[0] - a[0], c[1] - a[1]);
                    let den = d[0] * ey - d[1] * ex;
                    if den.abs() < 1e-9 {
                        continue;
                    }
                    let (wx, wy) = (a[0] - cam[0], a[1] - cam[1]);
                    let (t, s) = ((wx * ey - wy * ex) / den, (wx * d[1] - wy * d[0]) / den);
                    if t > 0.0 && (0.0..=1.0).contains(&s) && best.is_none_or(|(bt, _)| t < bt) {
                        best = Some((t, circles.len() + j));
                    }
                }
            }
            if let Some((t, i)) = best {
                for h in 0..5 {
                    clusters[i].push(det.obstacle_cloud.len() as u32);
                    det.obstacle_cloud.push([cam[0] + t * d[0], cam[1] + t * d[1], 0.1 + 0.1 * h as f32]);
                }
            }
        }
        det.clusters = clusters;
        det
    }

    fn measure(det: &Detection) -> Vec<Option<Measurement>> {
        measure_with(det, &TrackerParams::default())
    }

    fn measure_with(det: &Detection, tracker: &TrackerParams) -> Vec<Option<Measurement>> {
        let pose = Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: 0.0 };
        cluster_measurements(det, pose, &Extrinsics::default(), &Intrinsics::d435_848x480(), tracker, &PlannerParams::default())
    }

    fn square(c: [f32; 2], half: f32, yaw_deg: f32) -> Vec<[f32; 2]> {
        let (s, k) = yaw_deg.to_radians().sin_cos();
        [[-half, -half], [half, -half], [half, half], [-half, half]].iter().map(|p| [c[0] + k * p[0] - s * p[1], c[1] + s * p[0] + k * p[1]]).collect()
    }

    #[test]
    fn a_round_or_square_body_is_measured_at_its_centre_whichever_side_is_seen() {
        // The mean of the seen points lies on the seen side, 0.2 m in front
        // of a person-sized cylinder's centre; the measured centre does not.
        for c in [[2.0, 0.0], [1.5, 0.8], [3.0, -1.2]] {
            let m = measure(&seen(&[(c, 0.25)], &[]))[0].expect("measured");
            assert!((m.xy[0] - c[0]).hypot(m.xy[1] - c[1]) < 0.03, "cylinder at {c:?}: {m:?}");
            assert!((m.radius_m - 0.25).abs() < 0.03, "{m:?}");
        }
        // A box seen from near and off the line of sight too, where its centre lies behind
        // its near face along the face's normal, not along the line of sight (L-shape fit).
        for (c, yaw) in [([2.0, 0.0], 0.0), ([2.0, 0.0], 45.0), ([1.8, 0.6], 20.0), ([2.5, -0.8], 70.0), ([1.0, 0.2], 0.0), ([1.0, -0.3], 30.0), ([2.6, 0.3], 0.0)] {
            let m = measure(&seen(&[], &[square(c, 0.25, yaw)]))[0].expect("measured");
            assert!((m.xy[0] - c[0]).hypot(m.xy[1] - c[1]) < 0.03, "0.5 m square at {c:?}, {yaw}°: {m:?}");
        }
    }

    #[test]
    fn a_streak_along_the_line_of_sight_is_not_measured() {
        // Mixed pixels at a depth edge: a thin sheet along the ray, 1–1.6 m out.
        let mut det = Detection::default();
        let b: f32 = 0.3;
        for i in 0..30 {
            let r = 1.0 + 0.02 * i as f32;
            det.obstacle_cloud.push([0.1 + r * b.cos(), r * b.sin() + 0.002 * (i % 3) as f32, 0.1 + 0.01 * (i % 5) as f32]);
        }
        det.clusters = vec![(0..30).collect()];
        let lenient = TrackerParams { max_depth_spread_ratio: 1e6, ..TrackerParams::default() };
        assert_eq!(measure(&det), vec![None]);
        assert!(measure_with(&det, &lenient)[0].is_some(), "it is the spread that rules it out");
        // A face seen nearly edge-on, whose seen part slides along it.
        let det = seen(&[], &[vec![[2.0, 0.43], [2.8, 0.69], [2.8, 0.72], [2.0, 0.46]]]);
        assert_eq!(measure(&det), vec![None]);
        assert!(measure_with(&det, &lenient)[0].is_some(), "it is the spread that rules it out");
    }

    #[test]
    fn a_body_cut_by_the_side_of_the_image_is_measured_from_its_inner_edge() {
        // A person-sized cylinder half out of view on the right, and one on the left:
        // its centre is found from the edge it shows, as a `cut_radius_m` body.
        for c in [[1.2f32, -1.0], [1.6, 1.45]] {
            let det = seen(&[(c, 0.25)], &[]);
            let m = measure(&det)[0].expect("measured");
            assert!(m.cut, "{m:?}");
            assert!((m.xy[0] - c[0]).hypot(m.xy[1] - c[1]) < 0.05, "cylinder at {c:?}: {m:?}");
        }
        // A thinner one is off by about the difference in radius, towards the cut: a constant the track carries.
        let c = [1.2f32, -1.0];
        let m = measure(&seen(&[(c, 0.15)], &[]))[0].expect("measured");
        let off = (m.xy[0] - c[0]).hypot(m.xy[1] - c[1]);
        assert!(m.cut && off < 0.1 + 0.05 && m.xy[1] < c[1], "{m:?}, {off} m off");
        // A sliver at the side (less than twice `min_radius_m` across) is not measured.
        let det = seen(&[([1.0, -1.12], 0.25)], &[]);
        assert!(!det.clusters[0].is_empty(), "a sliver is seen");
        assert_eq!(measure(&det), vec![None]);
        let lenient = TrackerParams { min_radius_m: 0.01, ..TrackerParams::default() };
        assert!(measure_with(&det, &lenient)[0].is_some_and(|m| m.cut), "it is the width that rules it out");
    }

    #[test]
    fn a_body_partly_hidden_behind_a_nearer_one_is_not_measured() {
        // A person at 3 m half behind a box at 1 m: only the box is measured.
        let det = seen(&[([3.0, 0.6], 0.25)], &[square([1.0, 0.0], 0.15, 0.0)]);
        let m = measure(&det);
        assert_eq!(det.clusters.iter().filter(|c| !c.is_empty()).count(), 2, "both seen");
        assert!(m[0].is_none() && m[1].is_some(), "{m:?}");
        // Beside it, with a clear gap in bearing, both are.
        let det = seen(&[([3.0, 1.3], 0.25)], &[square([1.0, 0.0], 0.15, 0.0)]);
        assert!(measure(&det).iter().all(Option::is_some));
    }
}
