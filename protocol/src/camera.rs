//! Camera model shared by both ends of the link: intrinsics, the camera's
//! mount on the rover (extrinsics), and deprojection of a depth image into
//! points.
//!
//! Both the rover (when it builds a cloud) and the station (when it rebuilds
//! one from the organized depth that travels on the wire) call
//! [`deproject`], so the two sides produce bit-identical points.
//!
//! Frames: the camera frame is the optical one (x right, y down, z forward,
//! metres), as in librealsense and PCL's sample data. The rover frame follows
//! ROS REP-103 (x forward, y left, z up, origin on the ground under the rover's
//! centre).

use serde::{Deserialize, Serialize};

/// Lens distortion model, as librealsense names them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub enum Distortion {
    /// No distortion (the D435's depth stream reports this).
    #[default]
    None,
    /// Brown-Conrady, coefficients `[k1, k2, p1, p2, k3]`.
    BrownConrady,
    /// librealsense's inverse Brown-Conrady (what deprojection undoes directly).
    InverseBrownConrady,
}

/// Pinhole intrinsics of a depth stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    /// Focal lengths in pixels.
    pub fx: f32,
    pub fy: f32,
    /// Principal point in pixels.
    pub ppx: f32,
    pub ppy: f32,
    pub model: Distortion,
    pub coeffs: [f32; 5],
}

impl Intrinsics {
    /// Intrinsics of an ideal camera of `width`×`height` pixels with the given
    /// horizontal and vertical field of view (radians).
    pub fn from_fov(width: u32, height: u32, hfov: f32, vfov: f32) -> Self {
        let fx = width as f32 / (2.0 * (hfov / 2.0).tan());
        let fy = height as f32 / (2.0 * (vfov / 2.0).tan());
        Intrinsics {
            width,
            height,
            fx,
            fy,
            ppx: (width as f32 - 1.0) / 2.0,
            ppy: (height as f32 - 1.0) / 2.0,
            model: Distortion::None,
            coeffs: [0.0; 5],
        }
    }

    /// A D435 depth stream at 848×480 (87°×58° field of view).
    pub fn d435_848x480() -> Self {
        Self::from_fov(848, 480, 87f32.to_radians(), 58f32.to_radians())
    }

    /// Checks the values make sense (positive size and focal lengths, finite numbers).
    pub fn validate(&self) -> Result<(), CameraError> {
        if self.width == 0 || self.height == 0 {
            return Err(CameraError::Invalid("intrinsics: width and height must be > 0"));
        }
        if (self.width as u64) * (self.height as u64) > MAX_PIXELS {
            return Err(CameraError::Invalid("intrinsics: width × height exceeds 16 Mpx"));
        }
        let all = [self.fx, self.fy, self.ppx, self.ppy];
        if all.iter().chain(self.coeffs.iter()).any(|v| !v.is_finite()) {
            return Err(CameraError::Invalid("intrinsics: non-finite value"));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(CameraError::Invalid("intrinsics: focal lengths must be > 0"));
        }
        Ok(())
    }

    /// Pixel count, `width × height`.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// The largest image any decoder in this crate accepts (guards against
/// width×height overflow and memory exhaustion from a hostile header).
pub const MAX_PIXELS: u64 = 16 * 1024 * 1024;

/// Where the camera sits on the rover.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Extrinsics {
    /// Camera position in the rover frame (m): forward, left, up.
    pub x_m: f32,
    pub y_m: f32,
    pub height_m: f32,
    /// Downward tilt of the optical axis (rad, positive looks down).
    pub pitch_rad: f32,
    /// Roll about the optical axis (rad, positive clockwise seen from behind).
    pub roll_rad: f32,
    /// Heading offset (rad, positive to the left).
    pub yaw_rad: f32,
}

impl Default for Extrinsics {
    /// A D435 on a small rover: 0.25 m up, at the front, tilted 10° down.
    fn default() -> Self {
        Extrinsics { x_m: 0.1, y_m: 0.0, height_m: 0.25, pitch_rad: 10f32.to_radians(), roll_rad: 0.0, yaw_rad: 0.0 }
    }
}

impl Extrinsics {
    /// Largest accepted offset of the camera from the rover origin, forward or sideways (m).
    pub const MAX_OFFSET_M: f32 = 10.0;
    /// Accepted camera height above the ground (m): a little below it (a mount
    /// under a bumper) up to a mast.
    pub const HEIGHT_RANGE_M: std::ops::RangeInclusive<f32> = -1.0..=5.0;

    /// Checks the values make sense: all finite, the position within ±10 m
    /// (height within -1..=5 m) and every angle within ±π.
    pub fn validate(&self) -> Result<(), CameraError> {
        let fields = [
            ("x_m", self.x_m),
            ("y_m", self.y_m),
            ("height_m", self.height_m),
            ("pitch_rad", self.pitch_rad),
            ("roll_rad", self.roll_rad),
            ("yaw_rad", self.yaw_rad),
        ];
        for (field, value) in fields {
            if !value.is_finite() {
                return Err(CameraError::Extrinsic { field, value, problem: "must be finite" });
            }
        }
        let pi = std::f32::consts::PI;
        let checks: [(&'static str, f32, bool, &'static str); 6] = [
            ("x_m", self.x_m, self.x_m.abs() <= Self::MAX_OFFSET_M, "must be within ±10 m"),
            ("y_m", self.y_m, self.y_m.abs() <= Self::MAX_OFFSET_M, "must be within ±10 m"),
            ("height_m", self.height_m, Self::HEIGHT_RANGE_M.contains(&self.height_m), "must be within -1..=5 m"),
            ("pitch_rad", self.pitch_rad, self.pitch_rad.abs() <= pi, "must be within ±π rad"),
            ("roll_rad", self.roll_rad, self.roll_rad.abs() <= pi, "must be within ±π rad"),
            ("yaw_rad", self.yaw_rad, self.yaw_rad.abs() <= pi, "must be within ±π rad"),
        ];
        for (field, value, ok, problem) in checks {
            if !ok {
                return Err(CameraError::Extrinsic { field, value, problem });
            }
        }
        Ok(())
    }

    /// Rotation (row-major 3×3) and translation taking a camera-frame point
    /// (x right, y down, z forward) to the rover frame (x forward, y left, z up).
    pub fn camera_to_rover(&self) -> ([[f32; 3]; 3], [f32; 3]) {
        // Optical -> "body-aligned camera" (x fwd, y left, z up): x_b = z_o, y_b = -x_o, z_b = -y_o.
        let base = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        (mat_mul(&self.rotation(), &base), [self.x_m, self.y_m, self.height_m])
    }

    /// `Rz(yaw)·Ry(pitch)·Rx(roll)`: roll about x (forward), pitch about y
    /// (left; positive pitch = nose down), yaw about z (up), as REP-103 has it.
    pub fn rotation(&self) -> [[f32; 3]; 3] {
        let (sr, cr) = self.roll_rad.sin_cos();
        let (sp, cp) = self.pitch_rad.sin_cos();
        let (sy, cy) = self.yaw_rad.sin_cos();
        let rx = [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]];
        let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
        let rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
        mat_mul(&rz, &mat_mul(&ry, &rx))
    }

    /// Transforms camera-frame points into the rover frame, in place.
    pub fn to_rover_frame(&self, points: &mut [[f32; 3]]) {
        let (r, t) = self.camera_to_rover();
        for p in points.iter_mut() {
            let [x, y, z] = *p;
            *p = [
                r[0][0] * x + r[0][1] * y + r[0][2] * z + t[0],
                r[1][0] * x + r[1][1] * y + r[1][2] * z + t[1],
                r[2][0] * x + r[2][1] * y + r[2][2] * z + t[2],
            ];
        }
    }
}

fn mat_mul(a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let mut m = [[0.0f32; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Errors from camera-model validation.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum CameraError {
    #[error("{0}")]
    Invalid(&'static str),
    #[error("depth image has {got} pixels but the intrinsics say {width}×{height}")]
    SizeMismatch { got: usize, width: u32, height: u32 },
    /// An extrinsics field is non-finite or out of range.
    #[error("{field} = {value}: {problem}")]
    Extrinsic { field: &'static str, value: f32, problem: &'static str },
}

/// A 16-bit depth image with its scale: `depth[i] as f32 * depth_unit_m` metres, 0 = no data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    /// Metres per depth unit (the D435 default is 0.001).
    pub depth_unit_m: f32,
    /// Row-major depth values.
    pub data: Vec<u16>,
}

/// Which depths count as real measurements when building a cloud.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RangeLimits {
    /// Closer than this is dropped: the D435 reports random far values under ~0.1 m.
    pub min_m: f32,
    /// Farther than this is dropped: beyond the range we trust the stereo depth.
    pub max_m: f32,
}

impl Default for RangeLimits {
    fn default() -> Self {
        RangeLimits { min_m: 0.1, max_m: 6.0 }
    }
}

/// Deprojects every valid pixel of `depth` into camera-frame points.
///
/// Pixels that are 0 or outside `limits` produce no point. `decimation` keeps
/// every n-th pixel in both directions (1 = all). Points come out in row-major
/// pixel order, so the result is deterministic.
pub fn deproject(
    depth: &DepthImage,
    intr: &Intrinsics,
    limits: RangeLimits,
    decimation: u32,
    out: &mut Vec<[f32; 3]>,
) -> Result<(), CameraError> {
    deproject_inner(depth, intr, limits, decimation, out, None)
}

/// [`deproject`], also giving each point's pixel index (`v * width + u`) in
/// `pixels`, for whoever needs per-pixel data beside the points (labels, colour).
pub fn deproject_with_pixels(
    depth: &DepthImage,
    intr: &Intrinsics,
    limits: RangeLimits,
    decimation: u32,
    out: &mut Vec<[f32; 3]>,
    pixels: &mut Vec<u32>,
) -> Result<(), CameraError> {
    deproject_inner(depth, intr, limits, decimation, out, Some(pixels))
}

fn deproject_inner(
    depth: &DepthImage,
    intr: &Intrinsics,
    limits: RangeLimits,
    decimation: u32,
    out: &mut Vec<[f32; 3]>,
    mut pixels: Option<&mut Vec<u32>>,
) -> Result<(), CameraError> {
    intr.validate()?;
    if depth.width != intr.width || depth.height != intr.height || depth.data.len() != intr.pixels() {
        return Err(CameraError::SizeMismatch { got: depth.data.len(), width: intr.width, height: intr.height });
    }
    let step = decimation.max(1) as usize;
    out.clear();
    if let Some(px) = pixels.as_deref_mut() {
        px.clear();
    }
    let (w, h) = (intr.width as usize, intr.height as usize);
    let (inv_fx, inv_fy) = (1.0 / intr.fx, 1.0 / intr.fy);
    let unit = depth.depth_unit_m;
    // Precompute the raw limits in depth units so the inner loop compares integers.
    let lo = (limits.min_m / unit).ceil().max(1.0) as u32;
    let hi = (limits.max_m / unit).floor().min(u16::MAX as f32) as u32;
    for v in (0..h).step_by(step) {
        let row = &depth.data[v * w..(v + 1) * w];
        let y_n = (v as f32 - intr.ppy) * inv_fy;
        for u in (0..w).step_by(step) {
            let d = row[u] as u32;
            if d < lo || d > hi {
                continue;
            }
            let z = d as f32 * unit;
            let mut x = (u as f32 - intr.ppx) * inv_fx;
            let mut y = y_n;
            if intr.model != Distortion::None {
                (x, y) = undistort(intr, x, y);
            }
            out.push([x * z, y * z, z]);
            if let Some(px) = pixels.as_deref_mut() {
                px.push((v * w + u) as u32);
            }
        }
    }
    Ok(())
}

/// librealsense's `rs2_deproject_pixel_to_point` distortion handling.
fn undistort(intr: &Intrinsics, x: f32, y: f32) -> (f32, f32) {
    let c = &intr.coeffs;
    match intr.model {
        Distortion::None => (x, y),
        Distortion::InverseBrownConrady => {
            let r2 = x * x + y * y;
            let f = 1.0 + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2;
            let ux = x * f + 2.0 * c[2] * x * y + c[3] * (r2 + 2.0 * x * x);
            let uy = y * f + 2.0 * c[3] * x * y + c[2] * (r2 + 2.0 * y * y);
            (ux, uy)
        }
        Distortion::BrownConrady => {
            // Iterative inversion of the forward model (librealsense does 10 rounds).
            let (mut ux, mut uy) = (x, y);
            for _ in 0..10 {
                let r2 = ux * ux + uy * uy;
                let icdist = 1.0 / (1.0 + ((c[4] * r2 + c[1]) * r2 + c[0]) * r2);
                let dx = 2.0 * c[2] * ux * uy + c[3] * (r2 + 2.0 * ux * ux);
                let dy = 2.0 * c[3] * ux * uy + c[2] * (r2 + 2.0 * uy * uy);
                ux = (x - dx) * icdist;
                uy = (y - dy) * icdist;
            }
            (ux, uy)
        }
    }
}

/// Projects a camera-frame point to pixel coordinates (no distortion), the
/// inverse of [`deproject`]; `None` behind the camera.
pub fn project(intr: &Intrinsics, p: [f32; 3]) -> Option<(f32, f32)> {
    if p[2] <= 0.0 {
        return None;
    }
    Some((p[0] / p[2] * intr.fx + intr.ppx, p[1] / p[2] * intr.fy + intr.ppy))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deproject_then_project_round_trips() {
        let intr = Intrinsics::d435_848x480();
        let mut data = vec![0u16; intr.pixels()];
        data[100 * 848 + 200] = 1500;
        data[5] = 50; // 5 cm: below the D435's minimum, dropped
        let img = DepthImage { width: 848, height: 480, depth_unit_m: 0.001, data };
        let mut pts = Vec::new();
        deproject(&img, &intr, RangeLimits::default(), 1, &mut pts).unwrap();
        assert_eq!(pts.len(), 1);
        let (u, v) = project(&intr, pts[0]).unwrap();
        assert!((u - 200.0).abs() < 1e-3 && (v - 100.0).abs() < 1e-3, "{u} {v}");
        assert!((pts[0][2] - 1.5).abs() < 1e-6);
    }

    #[test]
    fn deproject_with_pixels_names_each_point_s_pixel() {
        let intr = Intrinsics::d435_848x480();
        let mut data = vec![0u16; intr.pixels()];
        for (i, d) in [(10 * 848 + 3, 900u16), (5, 50), (300 * 848 + 700, 2500)] {
            data[i] = d;
        }
        let img = DepthImage { width: 848, height: 480, depth_unit_m: 0.001, data };
        let (mut with, mut pixels, mut plain) = (Vec::new(), Vec::new(), Vec::new());
        deproject_with_pixels(&img, &intr, RangeLimits::default(), 1, &mut with, &mut pixels).unwrap();
        deproject(&img, &intr, RangeLimits::default(), 1, &mut plain).unwrap();
        assert_eq!(with, plain);
        assert_eq!(pixels, [10 * 848 + 3, 300 * 848 + 700], "the 5 cm pixel gives no point and no index");
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let intr = Intrinsics::d435_848x480();
        let img = DepthImage { width: 848, height: 480, depth_unit_m: 0.001, data: vec![0; 10] };
        assert!(matches!(deproject(&img, &intr, RangeLimits::default(), 1, &mut Vec::new()), Err(CameraError::SizeMismatch { .. })));
    }

    #[test]
    fn camera_looking_forward_maps_to_rover_forward() {
        let ex = Extrinsics { x_m: 0.0, y_m: 0.0, height_m: 0.3, pitch_rad: 0.0, roll_rad: 0.0, yaw_rad: 0.0 };
        let mut p = [[0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 0.3, 2.0]];
        ex.to_rover_frame(&mut p);
        assert!((p[0][0] - 2.0).abs() < 1e-6 && (p[0][2] - 0.3).abs() < 1e-6);
        assert!((p[1][1] + 1.0).abs() < 1e-6, "camera right is rover -y");
        assert!(p[2][2].abs() < 1e-6, "0.3 m below the optical axis is the ground");
    }

    #[test]
    fn pitched_camera_sees_ground_at_zero_height() {
        let ex = Extrinsics { pitch_rad: 20f32.to_radians(), ..Extrinsics::default() };
        // The optical axis hits the ground at height/tan(pitch) in front of the camera.
        let d = ex.height_m / ex.pitch_rad.sin();
        let mut p = [[0.0, 0.0, d]];
        ex.to_rover_frame(&mut p);
        assert!(p[0][2].abs() < 1e-5, "{:?}", p);
    }

    fn set(ex: &mut Extrinsics, field: &str, v: f32) {
        match field {
            "x_m" => ex.x_m = v,
            "y_m" => ex.y_m = v,
            "height_m" => ex.height_m = v,
            "pitch_rad" => ex.pitch_rad = v,
            "roll_rad" => ex.roll_rad = v,
            "yaw_rad" => ex.yaw_rad = v,
            _ => unreachable!("{field}"),
        }
    }

    const FIELDS: [&str; 6] = ["x_m", "y_m", "height_m", "pitch_rad", "roll_rad", "yaw_rad"];

    fn assert_fails(ex: &Extrinsics, field: &str) {
        match ex.validate() {
            Err(e @ CameraError::Extrinsic { field: f, .. }) => {
                assert_eq!(f, field);
                assert!(e.to_string().contains(field), "{e}");
            }
            other => panic!("{field}: expected an extrinsics error, got {other:?}"),
        }
    }

    #[test]
    fn default_extrinsics_validate() {
        Extrinsics::default().validate().unwrap();
    }

    #[test]
    fn non_finite_extrinsics_fail_naming_the_field() {
        for field in FIELDS {
            for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let mut ex = Extrinsics::default();
                set(&mut ex, field, v);
                assert_fails(&ex, field);
                assert!(ex.validate().unwrap_err().to_string().contains("finite"));
            }
        }
    }

    #[test]
    fn out_of_range_extrinsics_fail_naming_the_field() {
        let pi = std::f32::consts::PI;
        let bad: [(&str, &[f32]); 6] = [
            ("x_m", &[10.01, -10.01, 1e6]),
            ("y_m", &[10.01, -10.01]),
            ("height_m", &[-1.01, 5.01, 100.0]),
            ("pitch_rad", &[3.1416, -3.1416, 2.0 * pi]),
            ("roll_rad", &[3.1416, -3.1416]),
            ("yaw_rad", &[3.1416, -3.1416]),
        ];
        for (field, values) in bad {
            for &v in values {
                let mut ex = Extrinsics::default();
                set(&mut ex, field, v);
                assert_fails(&ex, field);
            }
        }
        // The bounds themselves are accepted.
        let good: [(&str, &[f32]); 6] = [
            ("x_m", &[10.0, -10.0]),
            ("y_m", &[10.0, -10.0]),
            ("height_m", &[-1.0, 5.0, 0.0]),
            ("pitch_rad", &[pi, -pi]),
            ("roll_rad", &[pi, -pi]),
            ("yaw_rad", &[pi, -pi]),
        ];
        for (field, values) in good {
            for &v in values {
                let mut ex = Extrinsics::default();
                set(&mut ex, field, v);
                assert_eq!(ex.validate(), Ok(()), "{field} = {v}");
            }
        }
    }
}
