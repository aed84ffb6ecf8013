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
/// not measured by the tracker (rad, about 3°).
const EDGE_BAND_RAD: f32 = 0.05;

/// What the tracker measures of each of a detection's clusters (`det.clusters`
/// order), in the odometry frame at `pose`: the mean of its points (robust to
/// the flying pixels a cluster's box stretches to) and the radius round it
/// that holds 90 % of them. None for a cluster the planner would not act on
/// (fewer than `planner.hit_points` points in its height band above the
/// ground), one outside the tracker's `min_radius_m..=max_radius_m` (a pole,
/// a face seen edge-on, a wall seen in part), or one cut by the side of the
/// image (`mount` and `intr` say where that is): its centre slides as more
/// comes into view.
pub fn cluster_measurements(det: &Detection, pose: Pose2D, mount: &Extrinsics, intr: &Intrinsics, tracker: &TrackerParams, planner: &PlannerParams) -> Vec<Option<Measurement>> {
    let body = pose.frame();
    let (left, right) = ((intr.ppx / intr.fx).atan() - EDGE_BAND_RAD, -((intr.width as f32 - intr.ppx) / intr.fx).atan() + EDGE_BAND_RAD);
    let mut dist = Vec::new();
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
            if points().any(|q| {
                let b = (q[1] - mount.y_m).atan2(q[0] - mount.x_m) - mount.yaw_rad;
                b > left || b < right
            }) {
                return None;
            }
            let n = cluster.len() as f32;
            let centre = points().fold([0.0f32; 2], |a, q| [a[0] + q[0] / n, a[1] + q[1] / n]);
            dist.clear();
            dist.extend(points().map(|q| (q[0] - centre[0]).hypot(q[1] - centre[1])));
            let k = ((dist.len() - 1) as f32 * 0.9) as usize;
            let radius_m = *dist.select_nth_unstable_by(k, f32::total_cmp).1;
            (radius_m >= tracker.min_radius_m && radius_m <= tracker.max_radius_m).then(|| Measurement { xy: body.to_odom(centre), radius_m })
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
            } else {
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
}
