//! Organized PCD files as depth frames: one file or a folder of them, in name order.
//!
//! A PCD carries points, not intrinsics, so each file's pinhole intrinsics
//! are estimated by least squares from its own organized points
//! (`u = fx·x/z + ppx`, `v = fy·y/z + ppy` over every valid pixel), and
//! the points' z becomes depth at the chosen depth unit. Deprojecting that
//! depth with those intrinsics gives back the file's points up to the depth
//! quantization.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use protocol::camera::{DepthImage, Extrinsics, Intrinsics};

use super::{Frame, FrameSource, Pacing, SourceError, SourceInfo};

/// One organized PCD turned into depth.
#[derive(Debug, Clone, PartialEq)]
pub struct PcdFrame {
    pub depth: DepthImage,
    pub intrinsics: Intrinsics,
    /// RMS pixel error of the intrinsics fit (a pinhole cloud gives ≈ 0).
    pub fit_rms_px: f64,
}

fn input_err(path: &Path, detail: impl Into<String>) -> SourceError {
    SourceError::Input {
        path: path.display().to_string(),
        detail: detail.into(),
    }
}

impl PcdFrame {
    /// Reads an organized PCD file at 1 mm depth units.
    pub fn read(path: &Path) -> Result<PcdFrame, SourceError> {
        Self::read_with_unit(path, 0.001)
    }

    /// Reads an organized PCD file; depth is `round(z / depth_unit_m)`.
    pub fn read_with_unit(path: &Path, depth_unit_m: f32) -> Result<PcdFrame, SourceError> {
        let bytes = std::fs::read(path).map_err(|e| input_err(path, e.to_string()))?;
        let cloud = protocol::pcd::parse(&bytes).map_err(|e| input_err(path, e.to_string()))?;
        if !cloud.is_organized() {
            return Err(input_err(
                path,
                "cloud is not organized (HEIGHT is 1): it cannot become a depth image",
            ));
        }
        Self::from_points(cloud.width, cloud.height, &cloud.points, depth_unit_m)
            .map_err(|d| input_err(path, d))
    }

    /// Builds depth and intrinsics from organized camera-frame points (NaN = no data).
    pub fn from_points(
        width: u32,
        height: u32,
        points: &[[f32; 3]],
        depth_unit_m: f32,
    ) -> Result<PcdFrame, String> {
        protocol::depth_codec::checked_pixels(width, height).map_err(|e| e.to_string())?;
        if points.len() != width as usize * height as usize {
            return Err(format!("{} points but {width}×{height}", points.len()));
        }
        if !(depth_unit_m.is_finite() && depth_unit_m > 0.0) {
            return Err("depth unit must be a positive number of metres".into());
        }
        let w = width as usize;
        // Normal equations of the two 1-D fits u ~ fx·(x/z) + ppx and v ~ fy·(y/z) + ppy.
        let (mut n, mut sx, mut sxx, mut su, mut sxu) = (0f64, 0f64, 0f64, 0f64, 0f64);
        let (mut sy, mut syy, mut sv, mut syv) = (0f64, 0f64, 0f64, 0f64);
        let mut data = Vec::with_capacity(points.len());
        for (i, p) in points.iter().enumerate() {
            let [x, y, z] = *p;
            if !(x.is_finite() && y.is_finite() && z.is_finite()) || z <= 0.0 {
                data.push(0);
                continue;
            }
            data.push((z / depth_unit_m).round().clamp(0.0, u16::MAX as f32) as u16);
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let (a, b) = (x as f64 / z as f64, y as f64 / z as f64);
            n += 1.0;
            sx += a;
            sxx += a * a;
            su += u;
            sxu += a * u;
            sy += b;
            syy += b * b;
            sv += v;
            syv += b * v;
        }
        // Says what is wrong: too few points, or points that do not spread across the image.
        let fit = |s: f64, ss: f64, t: f64, st: f64, axis: &str| -> Result<(f64, f64), String> {
            if n < 3.0 {
                return Err(format!("only {n} valid points (x, y, z finite, z > 0); 3 are needed to estimate the intrinsics"));
            }
            let det = n * ss - s * s;
            if det.abs() < 1e-12 * n * n {
                return Err(format!(
                    "all {n} valid points lie on one ray in {axis} ({axis}/z does not vary): the camera's intrinsics cannot be estimated from them"
                ));
            }
            let f = (n * st - s * t) / det;
            Ok((f, (t - f * s) / n))
        };
        let (fx, ppx) = fit(sx, sxx, su, sxu, "x")?;
        let (fy, ppy) = fit(sy, syy, sv, syv, "y")?;
        if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) {
            return Err(format!(
                "points do not fit a forward-looking pinhole camera (fx {fx:.1}, fy {fy:.1})"
            ));
        }
        let mut se = 0f64;
        for (i, p) in points.iter().enumerate() {
            let [x, y, z] = *p;
            if x.is_finite() && y.is_finite() && z.is_finite() && z > 0.0 {
                let eu = fx * x as f64 / z as f64 + ppx - (i % w) as f64;
                let ev = fy * y as f64 / z as f64 + ppy - (i / w) as f64;
                se += eu * eu + ev * ev;
            }
        }
        let intrinsics = Intrinsics {
            width,
            height,
            fx: fx as f32,
            fy: fy as f32,
            ppx: ppx as f32,
            ppy: ppy as f32,
            model: protocol::camera::Distortion::None,
            coeffs: [0.0; 5],
        };
        intrinsics.validate().map_err(|e| e.to_string())?;
        Ok(PcdFrame {
            depth: DepthImage {
                width,
                height,
                depth_unit_m,
                data,
            },
            intrinsics,
            fit_rms_px: (se / n).sqrt(),
        })
    }
}

/// A file or a folder of organized PCDs played as a frame source.
pub struct PcdSequence {
    files: Vec<PathBuf>,
    next: usize,
    extrinsics: Extrinsics,
    pacing: Pacing,
    fps: f32,
    first: PcdFrame,
    started: Option<Instant>,
}

impl PcdSequence {
    /// Opens `path` (a `.pcd` file, or a folder whose `*.pcd` files play in name order).
    /// Frames are `1/fps` apart in capture time.
    pub fn open(
        path: &Path,
        extrinsics: Extrinsics,
        fps: f32,
        pacing: Pacing,
    ) -> Result<PcdSequence, SourceError> {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(input_err(path, format!("fps must be > 0 (got {fps})")));
        }
        extrinsics.validate().map_err(|e| input_err(path, format!("extrinsics: {e}")))?;
        let files = if path.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| input_err(path, e.to_string()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("pcd")))
                .collect();
            v.sort();
            v
        } else {
            vec![path.to_path_buf()]
        };
        let first_path = files
            .first()
            .ok_or_else(|| input_err(path, "folder has no .pcd files"))?;
        let first = PcdFrame::read(first_path)?;
        Ok(PcdSequence {
            files,
            next: 0,
            extrinsics,
            pacing,
            fps,
            first,
            started: None,
        })
    }
}

impl FrameSource for PcdSequence {
    fn info(&self) -> SourceInfo {
        SourceInfo {
            camera_model: "PCD sequence".into(),
            intrinsics: self.first.intrinsics,
            extrinsics: self.extrinsics,
            depth_unit_m: self.first.depth.depth_unit_m,
            fps: Some(self.fps),
        }
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let Some(path) = self.files.get(self.next) else {
            return Ok(None);
        };
        let f = if self.next == 0 {
            self.first.clone()
        } else {
            PcdFrame::read(path)?
        };
        let seq = self.next as u64;
        let capture_us = (seq as f64 * 1e6 / self.fps as f64).round() as u64;
        if self.pacing == Pacing::RealTime {
            let start = *self.started.get_or_insert_with(Instant::now);
            let due = start + Duration::from_micros(capture_us);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        self.next += 1;
        Ok(Some(Frame {
            sequence: seq,
            capture_us,
            intrinsics: f.intrinsics,
            extrinsics: self.extrinsics,
            depth: f.depth,
            odometry: None,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::camera::{deproject, RangeLimits};

    #[test]
    fn bad_extrinsics_are_refused_naming_the_input() {
        let dir = tempfile::tempdir().unwrap();
        let bad = Extrinsics { height_m: 50.0, ..Default::default() };
        let e = PcdSequence::open(dir.path(), bad, 30.0, Pacing::AsFastAsPossible).err().expect("50 m camera height accepted").to_string();
        assert!(e.contains("height_m") && e.contains(&dir.path().display().to_string()), "{e}");
    }

    #[test]
    fn a_cloud_that_cannot_give_intrinsics_says_why() {
        // 640×480 identical valid points: plenty of points, all on one ray.
        let pts = vec![[0.1f32, 0.2, 1.0]; 640 * 480];
        let e = PcdFrame::from_points(640, 480, &pts, 0.001).err().unwrap();
        assert!(e.contains("307200 valid points lie on one ray") && !e.contains("too few"), "{e}");
        let mut few = vec![[f32::NAN; 3]; 4 * 3];
        few[0] = [0.1, 0.2, 1.0];
        let e = PcdFrame::from_points(4, 3, &few, 0.001).err().unwrap();
        assert!(e.contains("only 1 valid points"), "{e}");
    }

    #[test]
    fn intrinsics_are_recovered_from_a_pinhole_cloud() {
        let intr = Intrinsics {
            ppx: 300.5,
            ppy: 250.25,
            ..Intrinsics::from_fov(640, 480, 1.0, 0.8)
        };
        let img = protocol::depth_codec::synthetic_frame(640, 480, 3);
        let mut pts = Vec::new();
        // Deproject every pixel in place (NaN where no depth) to make an organized cloud.
        for v in 0..480 {
            for u in 0..640 {
                let d = img.data[v * 640 + u];
                if d == 0 {
                    pts.push([f32::NAN; 3]);
                } else {
                    let z = d as f32 * 0.001;
                    pts.push([
                        (u as f32 - intr.ppx) / intr.fx * z,
                        (v as f32 - intr.ppy) / intr.fy * z,
                        z,
                    ]);
                }
            }
        }
        let f = PcdFrame::from_points(640, 480, &pts, 0.001).unwrap();
        assert!(
            (f.intrinsics.fx - intr.fx).abs() < 0.01,
            "{} vs {}",
            f.intrinsics.fx,
            intr.fx
        );
        assert!((f.intrinsics.fy - intr.fy).abs() < 0.01);
        assert!((f.intrinsics.ppx - intr.ppx).abs() < 0.01);
        assert!((f.intrinsics.ppy - intr.ppy).abs() < 0.01);
        assert!(f.fit_rms_px < 0.01, "{}", f.fit_rms_px);
        assert_eq!(f.depth.data, img.data);
        let mut back = Vec::new();
        deproject(
            &f.depth,
            &f.intrinsics,
            RangeLimits {
                min_m: 0.0,
                max_m: 100.0,
            },
            1,
            &mut back,
        )
        .unwrap();
        let orig: Vec<_> = pts.iter().filter(|p| p[2].is_finite()).collect();
        assert_eq!(back.len(), orig.len());
        for (a, b) in back.iter().zip(orig) {
            assert!(
                (a[0] - b[0]).abs() < 1e-3
                    && (a[1] - b[1]).abs() < 1e-3
                    && (a[2] - b[2]).abs() < 1e-6
            );
        }
    }

    #[test]
    fn unusable_clouds_are_errors() {
        assert!(PcdFrame::from_points(2, 2, &[[f32::NAN; 3]; 4], 0.001).is_err());
        assert!(PcdFrame::from_points(2, 2, &[[0.0, 0.0, 1.0]; 3], 0.001).is_err());
        assert!(PcdFrame::from_points(0, 2, &[], 0.001).is_err());
    }
}
