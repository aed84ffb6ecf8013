//! [`DetectAndPlan`]: the station's per-frame processor. Decodes the frame's
//! depth, deprojects it, moves the points into the rover frame, runs the
//! detection pipeline (zone-wise ground by default) and the planner.

use std::time::Instant;

use protocol::camera::{deproject, DepthImage, RangeLimits};
use protocol::config::ConfigError;
use protocol::depth_codec::{decode_frame_into, decode_points, DepthDecoder};
use protocol::messages::{CloudFrame, CodecId};
use serde::{Deserialize, Serialize};

use crate::pipeline::obstacles::Obstacle;
use crate::pipeline::{Detection, GroundSurface, Pipeline, PipelineError, PipelineParams};
use crate::planner::{Plan, PlanInput, Planner, PlannerParamError, PlannerParams};
use crate::processor::{Decision, FrameContext, FrameProcessor, ProcessError};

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

/// What the last frame gave, for displays and logs.
#[derive(Debug, Clone, Default)]
pub struct FrameReport {
    pub frame_sequence: u64,
    pub points: usize,
    pub plan: Option<Plan>,
    /// Obstacles in the rover frame.
    pub obstacles: Vec<Obstacle>,
    pub plane: Option<[f32; 4]>,
    pub ground: GroundSurface,
    pub pipeline_ms: f64,
    pub total_ms: f32,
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
    report: FrameReport,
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
            report: FrameReport::default(),
        })
    }

    /// The last frame's details.
    pub fn report(&self) -> &FrameReport {
        &self.report
    }

    /// Processes one frame into a plan (the [`FrameProcessor`] impl wraps this).
    pub fn plan_frame(&mut self, frame: &CloudFrame, ctx: &FrameContext) -> Result<Plan, ProcessError> {
        let t0 = Instant::now();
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
        self.obstacle_points.clear();
        for c in det.oversized.iter().chain(&det.clusters) {
            self.obstacle_points.extend(c.iter().map(|&i| det.obstacle_cloud[i as usize]));
        }
        let latency_s = self.cfg.fixed_latency_s.unwrap_or(ctx.latency_s);
        let plan = self.planner.plan(&PlanInput {
            obstacle_points: &self.obstacle_points,
            hazard_points: &det.hazard_cloud,
            cloud: &self.points,
            ground: &det.ground,
            pose: frame.odometry,
            latency_s,
        });
        self.report = FrameReport {
            frame_sequence: frame.sequence,
            points: self.points.len(),
            plan: Some(plan.clone()),
            plane: det.plane,
            ground: det.ground,
            pipeline_ms: det.timings.total,
            obstacles: det.obstacles,
            total_ms: t0.elapsed().as_secs_f32() * 1e3,
        };
        Ok(plan)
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
        })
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
