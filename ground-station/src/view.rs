//! What the station saw and decided on one frame, in a form to look at: the
//! dashboard, the Foxglove server and MCAP recordings all show this one
//! [`FrameView`], built by the processor on its own thread (so the async
//! link never does the work) and shared behind an `Arc`.
//!
//! Sizes are bounded whatever the frame: at most [`MAX_VIEW_POINTS`] points
//! (every n-th voxel), a depth thumbnail at most [`THUMB_MAX_WIDTH`] wide.

use protocol::camera::DepthImage;
use protocol::messages::Pose2D;
use serde::Serialize;

use crate::detect_and_plan::ReportedObstacle;
use crate::pipeline::Detection;
use crate::planner::MovingObstacle;
use crate::planner::Plan;

/// Points kept for the view (the rest are skipped evenly).
pub const MAX_VIEW_POINTS: usize = 8000;
/// Widest depth thumbnail (pixels); 848×480 becomes 212×120.
pub const THUMB_MAX_WIDTH: u32 = 212;

/// What a point of the view is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[repr(u8)]
pub enum PointClass {
    Ground = 0,
    Obstacle = 1,
    /// Below the ground by more than a step: a ditch's floor, past a drop-off.
    Hazard = 2,
}

/// Voxel points in the rover frame (m; x forward, y left, z up), with their class.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ViewPoints {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    pub class: Vec<u8>,
}

impl ViewPoints {
    pub fn len(&self) -> usize {
        self.x.len()
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// A depth image shrunk for looking at: one byte a pixel, 0 = no depth,
/// 1..=255 near → far, linear up to `max_m`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DepthThumb {
    pub width: u32,
    pub height: u32,
    pub max_m: f32,
    #[serde(serialize_with = "base64_bytes")]
    pub data: Vec<u8>,
    /// The same pixels in mm (0 = no depth), for tools that want metres.
    #[serde(skip)]
    pub mm: Vec<u16>,
}

fn base64_bytes<S: serde::Serializer>(b: &[u8], s: S) -> Result<S::Ok, S::Error> {
    use base64::Engine;
    s.serialize_str(&base64::engine::general_purpose::STANDARD.encode(b))
}

impl DepthThumb {
    /// Every n-th pixel of every n-th row, n so the width fits [`THUMB_MAX_WIDTH`].
    pub fn of(depth: &DepthImage, max_m: f32) -> DepthThumb {
        if depth.width == 0 || depth.height == 0 || depth.data.len() < (depth.width * depth.height) as usize {
            return DepthThumb::default();
        }
        let step = depth.width.div_ceil(THUMB_MAX_WIDTH).max(1);
        let (width, height) = (depth.width / step, depth.height / step);
        let scale = 254.0 * depth.depth_unit_m / max_m.max(1e-3);
        let to_mm = depth.depth_unit_m * 1000.0;
        let mut data = Vec::with_capacity((width * height) as usize);
        let mut mm = Vec::with_capacity((width * height) as usize);
        for r in 0..height {
            let row = &depth.data[(r * step * depth.width) as usize..];
            for c in 0..width {
                let d = row[(c * step) as usize];
                data.push(if d == 0 { 0 } else { 1 + (d as f32 * scale).min(254.0) as u8 });
                mm.push((d as f32 * to_mm).round().min(u16::MAX as f32) as u16);
            }
        }
        DepthThumb { width, height, max_m, data, mm }
    }
}

/// Per-stage time of the frame (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageMs {
    pub pipeline: f64,
    pub tracking: f64,
    /// Decode + pipeline + tracking + planner.
    pub total: f64,
}

/// The plan, flattened for display.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ViewPlan {
    pub reason: protocol::messages::SteerReason,
    pub linear_mps: f32,
    pub angular_radps: f32,
    pub heading_rad: Option<f32>,
    pub aim_rad: f32,
    pub clearance_m: f32,
    pub goal_bearing_rad: f32,
    pub goal_distance_m: Option<f32>,
}

impl From<&Plan> for ViewPlan {
    fn from(p: &Plan) -> Self {
        ViewPlan {
            reason: p.reason,
            linear_mps: p.twist.linear_mps,
            angular_radps: p.twist.angular_radps,
            heading_rad: p.heading_rad,
            aim_rad: p.aim_rad,
            clearance_m: p.clearance_m,
            goal_bearing_rad: p.goal_bearing_rad,
            goal_distance_m: p.goal_distance_m,
        }
    }
}

/// An obstacle as shown: its box on the ground and what the tracker knows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ViewObstacle {
    /// 0 = not tracked.
    pub track_id: u64,
    /// Rover frame (m).
    pub center: [f32; 2],
    pub half: [f32; 2],
    /// Height of the box's bottom and top (m, rover frame).
    pub z: [f32; 2],
    pub distance_m: f32,
    /// Rover axes (m/s).
    pub velocity: [f32; 2],
    pub moving: bool,
    pub confirmed: bool,
}

impl From<&ReportedObstacle> for ViewObstacle {
    fn from(r: &ReportedObstacle) -> Self {
        let o = &r.obstacle;
        ViewObstacle {
            track_id: r.track_id,
            center: [(o.min[0] + o.max[0]) / 2.0, (o.min[1] + o.max[1]) / 2.0],
            half: [(o.max[0] - o.min[0]) / 2.0, (o.max[1] - o.min[1]) / 2.0],
            z: [o.min[2], o.max[2]],
            distance_m: o.nearest_m,
            velocity: r.velocity_mps,
            moving: r.moving,
            confirmed: r.confirmed,
        }
    }
}

/// A tracked mover as the planner was given it (rover frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ViewMover {
    pub track_id: u64,
    pub position: [f32; 2],
    pub velocity: [f32; 2],
    pub radius_m: f32,
}

impl From<&MovingObstacle> for ViewMover {
    fn from(m: &MovingObstacle) -> Self {
        ViewMover { track_id: m.track_id, position: m.position, velocity: m.velocity, radius_m: m.radius_m }
    }
}

/// Rover pose in the odometry frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ViewPose {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
}

impl From<Pose2D> for ViewPose {
    fn from(p: Pose2D) -> Self {
        ViewPose { x: p.x_m, y: p.y_m, yaw: p.yaw_rad }
    }
}

/// Where the camera sits on the rover: its optical frame (x right, y down,
/// z forward) in the rover frame, as a translation (m) and a unit
/// quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ViewCamera {
    pub translation: [f32; 3],
    pub rotation_xyzw: [f32; 4],
}

impl From<&protocol::camera::Extrinsics> for ViewCamera {
    fn from(e: &protocol::camera::Extrinsics) -> Self {
        let (r, t) = e.camera_to_rover();
        let m = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
        let q = nalgebra::UnitQuaternion::from_matrix(&m);
        ViewCamera { translation: t, rotation_xyzw: [q.i, q.j, q.k, q.w] }
    }
}

/// One frame, as the station saw it and what it decided.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FrameView {
    pub sequence: u64,
    /// Source clock of the frame (µs): camera, simulator or recording time.
    pub source_us: u64,
    pub width: u32,
    pub height: u32,
    pub pose: Option<ViewPose>,
    /// The goal planned towards (odometry frame).
    pub goal: Option<[f32; 2]>,
    /// The camera's mount (from the rover's Hello).
    pub camera: Option<ViewCamera>,
    /// Ground plane `a x + b y + c z + d = 0` (rover frame), with the plane method.
    pub plane: Option<[f32; 4]>,
    pub points: ViewPoints,
    pub obstacles: Vec<ViewObstacle>,
    pub moving: Vec<ViewMover>,
    pub plan: Option<ViewPlan>,
    pub depth: Option<DepthThumb>,
    pub stage_ms: StageMs,
}

impl ViewPoints {
    /// The detection's ground, obstacle and hazard voxels, evenly thinned to
    /// at most [`MAX_VIEW_POINTS`].
    pub fn of(det: &Detection) -> ViewPoints {
        let total = det.ground_cloud.len() + det.obstacle_cloud.len() + det.hazard_cloud.len();
        let step = total.div_ceil(MAX_VIEW_POINTS).max(1);
        let mut v = ViewPoints::default();
        let mut i = 0usize;
        for (cloud, class) in [(&det.ground_cloud, PointClass::Ground), (&det.obstacle_cloud, PointClass::Obstacle), (&det.hazard_cloud, PointClass::Hazard)] {
            for p in cloud.iter() {
                if i % step == 0 {
                    v.x.push(p[0]);
                    v.y.push(p[1]);
                    v.z.push(p[2]);
                    v.class.push(class as u8);
                }
                i += 1;
            }
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thumbnail_fits_the_width_and_keeps_no_depth_as_zero() {
        let (w, h) = (848u32, 480u32);
        let mut data = vec![0u16; (w * h) as usize];
        for (i, d) in data.iter_mut().enumerate() {
            // Left half empty, right half at 3 m; one far pixel past max.
            if (i as u32 % w) >= w / 2 {
                *d = 3000;
            }
        }
        data[(w - 4) as usize] = 60_000;
        let t = DepthThumb::of(&DepthImage { width: w, height: h, depth_unit_m: 0.001, data }, 6.0);
        assert_eq!((t.width, t.height), (212, 120));
        assert_eq!(t.data.len(), 212 * 120);
        assert_eq!(t.data[0], 0, "no depth stays 0");
        assert_eq!(t.data[150], 1 + 127, "3 m of 6 m is the middle");
        assert_eq!(t.data[211], 255, "past max_m saturates");
        assert_eq!((t.mm[0], t.mm[150], t.mm[211]), (0, 3000, 60_000), "mm keep the depth");
        // A truncated image gives an empty thumbnail, not a panic.
        let t = DepthThumb::of(&DepthImage { width: 10, height: 10, depth_unit_m: 0.001, data: vec![0; 5] }, 6.0);
        assert_eq!((t.width, t.data.len()), (0, 0));
    }

    #[test]
    fn the_camera_quaternion_turns_optical_axes_into_the_rover_frame() {
        let e = protocol::camera::Extrinsics::default();
        let c = ViewCamera::from(&e);
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(c.rotation_xyzw[3], c.rotation_xyzw[0], c.rotation_xyzw[1], c.rotation_xyzw[2]));
        let (r, t) = e.camera_to_rover();
        for axis in 0..3 {
            let mut v = [0.0f32; 3];
            v[axis] = 1.0;
            let got = q * nalgebra::Vector3::from(v);
            for i in 0..3 {
                assert!((got[i] - r[i][axis]).abs() < 1e-5, "axis {axis}: {got:?} vs column {:?}", (0..3).map(|k| r[k][axis]).collect::<Vec<_>>());
            }
        }
        assert_eq!(c.translation, t);
    }

    #[test]
    fn points_are_thinned_to_the_cap_with_their_classes() {
        let det = Detection {
            ground_cloud: vec![[1.0, 0.0, 0.0]; 10_000],
            obstacle_cloud: vec![[2.0, 0.5, 0.3]; 6_000],
            hazard_cloud: vec![[3.0, -0.5, -0.4]; 100],
            ..Default::default()
        };
        let v = ViewPoints::of(&det);
        assert!(v.len() <= MAX_VIEW_POINTS && v.len() > MAX_VIEW_POINTS / 2, "{}", v.len());
        for c in [PointClass::Ground, PointClass::Obstacle, PointClass::Hazard] {
            assert!(v.class.contains(&(c as u8)), "{c:?} lost");
        }
        let first_hazard = v.class.iter().position(|&c| c == 2).unwrap();
        assert_eq!((v.x[first_hazard], v.z[first_hazard]), (3.0, -0.4));
    }
}
