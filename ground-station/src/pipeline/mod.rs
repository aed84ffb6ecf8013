//! The obstacle-detection pipeline: plain functions over flat point buffers,
//! one module per stage, named as in the literature.
//!
//! pass-through → voxel grid → ground → Euclidean clusters → obstacle
//! summaries. The ground is zone-wise in the rover frame (`zone_ground`: ramps,
//! hills and the camera's pitch are ground; kerbs, ditch floors and drops are
//! not) or, as the paper and PCL do it, one RANSAC plane (`ransac_plane`,
//! [`GroundMethod::Plane`]). Each PCL stage matches PCL 1.13's semantics
//! (proven by `ground-station/tests/pipeline_vs_pcl.rs` on PCL's own outputs).
//! No I/O, no globals; [`Pipeline`] keeps the buffers between frames so a
//! steady stream of frames allocates little.

pub mod euclidean_clusters;
pub mod obstacles;
pub mod pass_through;
pub mod ransac_plane;
pub mod voxel_grid;
pub mod zone_ground;

use std::time::Instant;

use serde::{Deserialize, Serialize};

use euclidean_clusters::{euclidean_clusters_validated, ClusterParams, ClusterScratch};
use obstacles::Obstacle;
use pass_through::PassThroughParams;
use ransac_plane::{ransac_plane_validated, RansacParams};
use voxel_grid::{pass_through_voxel_grid_validated, VoxelGridParams, VoxelScratch};
use zone_ground::{zone_ground_validated, ZoneGroundParams, ZoneMap, ZoneScratch};

/// Why the pipeline (or one stage) refused its input or parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error("parameter {name}: {problem}")]
    Param { name: &'static str, problem: String },
    #[error("the input cloud is empty")]
    EmptyCloud,
    #[error("the input cloud has {0} points and none is finite (all NaN/Inf)")]
    NoFinitePoints(usize),
    #[error("{0} points exceed the 2^32 a cloud may hold")]
    TooManyPoints(usize),
    #[error("voxel grid cannot be indexed: {0}")]
    VoxelOverflow(String),
    #[error("no ground plane: {0}")]
    NoPlane(String),
}

impl PipelineError {
    pub(crate) fn param(name: &'static str, problem: String) -> Self {
        PipelineError::Param { name, problem }
    }
}

/// How the pipeline finds the ground.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundMethod {
    /// Zone-wise planes grown from under the rover ([`zone_ground`]); needs the
    /// rover frame (z up, the ground under the rover at z = 0).
    #[default]
    Zones,
    /// One RANSAC plane ([`ransac_plane`]): the paper's and PCL's baseline, in any frame.
    Plane,
}

/// All stage parameters; `serde` loads them from TOML/JSON with every field optional.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineParams {
    pub pass: PassThroughParams,
    pub voxel: VoxelGridParams,
    /// `"zones"` (default) or `"plane"`.
    pub ground: GroundMethod,
    pub ransac: RansacParams,
    pub zones: ZoneGroundParams,
    pub cluster: ClusterParams,
}

impl PipelineParams {
    /// Validates every stage's parameters (see each struct's field docs).
    pub fn validate(&self) -> Result<(), PipelineError> {
        self.pass.validate()?;
        self.voxel.validate()?;
        self.ransac.validate()?;
        if self.ground == GroundMethod::Zones {
            self.zones.validate()?;
            // The zones live in the rover frame; its marker is the +z ground prior.
            let up = self.ransac.up_axis.map(|a| a[2] / (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt());
            if !up.is_some_and(|c| c > 0.999) {
                return Err(PipelineError::param(
                    "ground",
                    format!("\"zones\" works in the rover frame (ransac.up_axis = [0, 0, 1]), got up_axis {:?}; use ground = \"plane\" in other frames", self.ransac.up_axis),
                ));
            }
        }
        self.cluster.validate()
    }
}

/// The ground a detection found.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum GroundSurface {
    /// None found: every voxel is an obstacle point.
    #[default]
    None,
    /// One plane `a x + b y + c z + d = 0` (unit normal).
    Plane([f32; 4]),
    Zones(ZoneMap),
}

impl GroundSurface {
    /// Height of `q` above the ground (plane: signed distance, normal up; none: z).
    pub fn height(&self, q: &[f32; 3]) -> f32 {
        match self {
            GroundSurface::None => q[2],
            GroundSurface::Plane(pl) => pl[2].signum() * (pl[0] * q[0] + pl[1] * q[1] + pl[2] * q[2] + pl[3]),
            GroundSurface::Zones(z) => z.height(q),
        }
    }
}

/// Wall-clock milliseconds per stage of one run. The pipeline fuses pass-through
/// and voxel grid, so `pass` is 0 and `voxel` covers both; `ransac` includes
/// removing the inliers.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimes {
    pub pass: f64,
    pub voxel: f64,
    pub ransac: f64,
    pub cluster: f64,
    pub total: f64,
}

/// What one pipeline run found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Detection {
    pub points_in: usize,
    pub after_pass: usize,
    pub after_voxel: usize,
    /// Ground voxels (the plane's inliers, or the zones' ground).
    pub plane_inliers: usize,
    pub obstacle_points: usize,
    /// Ground plane `a x + b y + c z + d = 0` (unit normal) of the plane method;
    /// `None` when no plane was found (every voxel is then an obstacle point) or with zones.
    pub plane: Option<[f32; 4]>,
    pub ground: GroundSurface,
    /// The ground voxels, in voxel order.
    pub ground_cloud: Vec<[f32; 3]>,
    /// Voxels more than `zones.max_step_m` below the ground (a ditch's floor,
    /// the floor past a drop-off; see `ZoneMap::is_below_ground`): hazards, not
    /// obstacles. Empty with the plane.
    pub hazard_cloud: Vec<[f32; 3]>,
    /// The other voxels (above the ground, or anywhere without ground), in voxel order.
    pub obstacle_cloud: Vec<[f32; 3]>,
    /// Clusters as indices into `obstacle_cloud`, largest first.
    pub clusters: Vec<Vec<u32>>,
    /// Clusters larger than `cluster.max_size` (still obstacles), largest first.
    pub oversized: Vec<Vec<u32>>,
    /// One summary per cluster, oversized ones first, then `clusters` in order.
    pub obstacles: Vec<Obstacle>,
    pub timings: StageTimes,
}

/// The pipeline with its parameters (validated once, at construction) and
/// its reusable buffers; one per stream of frames.
#[derive(Debug)]
pub struct Pipeline {
    params: PipelineParams,
    voxel: Vec<[f32; 3]>,
    voxel_scratch: VoxelScratch,
    cluster_scratch: ClusterScratch,
    zone_scratch: ZoneScratch,
    zones: ZoneMap,
    is_inlier: Vec<bool>,
}

impl Pipeline {
    /// Checks `params` (errors name the parameter) and allocates nothing yet.
    pub fn new(params: PipelineParams) -> Result<Self, PipelineError> {
        params.validate()?;
        Ok(Pipeline {
            params,
            voxel: Vec::new(),
            voxel_scratch: VoxelScratch::default(),
            cluster_scratch: ClusterScratch::default(),
            zone_scratch: ZoneScratch::default(),
            zones: ZoneMap::default(),
            is_inlier: Vec::new(),
        })
    }

    pub fn params(&self) -> &PipelineParams {
        &self.params
    }

    /// Runs every stage on `points` (any frame; NaN points allowed).
    ///
    /// Errors on an empty cloud or one with no finite point. A cloud with
    /// nothing inside the pass-through range is not an error: it yields an
    /// empty detection.
    pub fn run(&mut self, points: &[[f32; 3]]) -> Result<Detection, PipelineError> {
        let params = self.params;
        if points.is_empty() {
            return Err(PipelineError::EmptyCloud);
        }
        let t0 = Instant::now();
        // Pass-through and voxel grid run fused (one read of the input); their
        // time is reported under `voxel`.
        let after_pass = pass_through_voxel_grid_validated(points, &params.pass, &params.voxel, &mut self.voxel_scratch, &mut self.voxel)?;
        if after_pass == 0 && !points.iter().any(|p| p.iter().all(|v| v.is_finite())) {
            return Err(PipelineError::NoFinitePoints(points.len()));
        }
        let (t1, t2) = (t0, Instant::now());
        let mut det = Detection { points_in: points.len(), after_pass, after_voxel: self.voxel.len(), ..Default::default() };
        match params.ground {
            GroundMethod::Plane => match ransac_plane_validated(&self.voxel, &params.ransac) {
                Ok(fit) => {
                    det.plane = Some(fit.coefficients);
                    det.ground = GroundSurface::Plane(fit.coefficients);
                    det.plane_inliers = fit.inliers.len();
                    self.is_inlier.clear();
                    self.is_inlier.resize(self.voxel.len(), false);
                    for &i in &fit.inliers {
                        self.is_inlier[i as usize] = true;
                    }
                    split_by(&self.voxel, &self.is_inlier, &mut det.ground_cloud, &mut det.obstacle_cloud);
                }
                // Too few points or no valid plane: keep everything as obstacle points (the safe side).
                Err(PipelineError::NoPlane(_)) => det.obstacle_cloud.extend_from_slice(&self.voxel),
                Err(e) => return Err(e),
            },
            GroundMethod::Zones => {
                zone_ground_validated(&self.voxel, &params.zones, &mut self.zone_scratch, &mut self.zones, &mut self.is_inlier);
                for (p, &g) in self.voxel.iter().zip(&self.is_inlier) {
                    let out = if g {
                        &mut det.ground_cloud
                    } else if self.zones.is_below_ground(p) {
                        &mut det.hazard_cloud
                    } else {
                        &mut det.obstacle_cloud
                    };
                    out.push(*p);
                }
                det.plane_inliers = det.ground_cloud.len();
                det.ground = GroundSurface::Zones(self.zones.clone());
            }
        }
        det.obstacle_points = det.obstacle_cloud.len();
        let t3 = Instant::now();
        let found = euclidean_clusters_validated(&det.obstacle_cloud, &params.cluster, &mut self.cluster_scratch)?;
        det.obstacles = found
            .oversized
            .iter()
            .chain(&found.clusters)
            .map(|c| Obstacle::from_cluster(&det.obstacle_cloud, c))
            .collect();
        det.clusters = found.clusters;
        det.oversized = found.oversized;
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        det.timings = StageTimes { pass: ms(t0, t1), voxel: ms(t1, t2), ransac: ms(t2, t3), cluster: ms(t3, t4), total: ms(t0, t4) };
        Ok(det)
    }
}

/// Appends the points whose flag is set to `yes` and the others to `no`, in
/// order. Branch-free: each point is written to both ends and only one
/// advances (the flags change often along the voxel order).
fn split_by(points: &[[f32; 3]], flags: &[bool], yes: &mut Vec<[f32; 3]>, no: &mut Vec<[f32; 3]>) {
    let n = points.len().min(flags.len());
    yes.reserve(n);
    no.reserve(n);
    let (mut ny, mut nn) = (yes.len(), no.len());
    let (py, pn) = (yes.as_mut_ptr(), no.as_mut_ptr());
    for (p, &f) in points[..n].iter().zip(&flags[..n]) {
        // SAFETY: ny and nn grow by at most n in all, within the capacity reserved above.
        unsafe {
            py.add(ny).write(*p);
            pn.add(nn).write(*p);
        }
        ny += f as usize;
        nn += !f as usize;
    }
    // SAFETY: every element below the new lengths was written above or before.
    unsafe {
        yes.set_len(ny);
        no.set_len(nn);
    }
}

/// Runs the pipeline once with fresh buffers (see [`Pipeline::run`]).
pub fn run(points: &[[f32; 3]], params: &PipelineParams) -> Result<Detection, PipelineError> {
    Pipeline::new(*params)?.run(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_and_all_nan_clouds_are_errors() {
        let p = PipelineParams::default();
        assert_eq!(run(&[], &p).unwrap_err(), PipelineError::EmptyCloud);
        let e = run(&[[f32::NAN; 3]; 10], &p).unwrap_err();
        assert_eq!(e, PipelineError::NoFinitePoints(10));
        assert!(e.to_string().contains("none is finite"));
    }

    #[test]
    fn nothing_in_range_is_an_empty_detection() {
        let d = run(&[[100.0, 0.0, 0.0]], &PipelineParams::default()).unwrap();
        assert_eq!((d.after_pass, d.after_voxel, d.obstacles.len()), (0, 0, 0));
    }

    #[test]
    fn every_bad_parameter_is_named() {
        let cases: [(fn(&mut PipelineParams), &str); 7] = [
            (|p| p.ransac.up_axis = None, "ground"),
            (|p| p.zones.max_step_m = 0.0, "zones.max_step_m"),
            (|p| p.voxel.leaf = 0.0, "voxel.leaf"),
            (|p| p.pass.min = 5.0, "pass.min/max"),
            (|p| p.cluster.tolerance = -0.1, "cluster.tolerance"),
            (|p| p.ransac.max_iterations = 0, "ransac.max_iterations"),
            (|p| p.cluster.min_size = 0, "cluster.min_size"),
        ];
        for (edit, name) in cases {
            let mut p = PipelineParams::default();
            edit(&mut p);
            let e = run(&[[1.0, 0.0, 0.0]], &p).unwrap_err();
            assert!(matches!(&e, PipelineError::Param { name: n, .. } if *n == name), "{name}: {e}");
        }
    }

    #[test]
    fn params_load_from_partial_toml() {
        let p: PipelineParams = toml::from_str("[voxel]\nleaf = 0.02\n[ransac]\nup_axis = [0.0, -1.0, 0.0]\n").unwrap();
        assert_eq!(p.voxel.leaf, 0.02);
        assert_eq!(p.ransac.up_axis, Some([0.0, -1.0, 0.0]));
        assert_eq!(p.cluster, ClusterParams::default());
        assert!(toml::from_str::<PipelineParams>("[voxel]\nlef = 1\n").is_err());
    }

    /// A floor with two boxes on it, in the rover frame (x forward, z up), 0.3 m
    /// below the origin: the plane finds it anywhere.
    #[test]
    fn finds_boxes_on_a_floor() {
        let mut pts = Vec::new();
        for i in 0..150 {
            for j in 0..100 {
                pts.push([0.5 + i as f32 * 0.02, -1.0 + j as f32 * 0.02, -0.3]);
            }
        }
        for (cx, cy) in [(1.5f32, -0.5f32), (2.5, 0.4)] {
            for i in 0..10 {
                for j in 0..10 {
                    for k in 0..10 {
                        pts.push([cx + i as f32 * 0.02, cy + j as f32 * 0.02, -0.25 + k as f32 * 0.02]);
                    }
                }
            }
        }
        pts.push([f32::NAN, 0.0, 0.0]);
        let d = run(&pts, &PipelineParams { ground: GroundMethod::Plane, ..Default::default() }).unwrap();
        let plane = d.plane.unwrap();
        assert!(plane[2].abs() > 0.999 && (plane[3] / plane[2] - 0.3).abs() < 0.01, "{plane:?}");
        assert_eq!(d.clusters.len(), 2, "{:?}", d.obstacles);
        let near = d.obstacles.iter().map(|o| o.nearest_m).fold(f32::INFINITY, f32::min);
        assert!((1.5..1.7).contains(&near), "{near}");
        assert!(d.obstacles.iter().all(|o| o.min[2] > -0.3 && o.max[2] < 0.0));
    }

    /// The same boxes on a floor at z = 0 with a ditch: the zones keep the
    /// boxes as obstacles and the ditch's floor as a hazard.
    #[test]
    fn zones_separate_obstacles_from_hazards() {
        let mut pts = Vec::new();
        for i in 0..150 {
            for j in 0..100 {
                let (x, y) = (0.5 + i as f32 * 0.02, -1.0 + j as f32 * 0.02);
                let ditch = (1.0..1.3).contains(&x) && y > 0.2;
                pts.push([x, y, if ditch { -0.3 } else { 0.0 }]);
            }
        }
        for (cx, cy) in [(1.5f32, -0.5f32), (2.5, 0.4)] {
            for i in 0..10 {
                for j in 0..10 {
                    for k in 0..10 {
                        pts.push([cx + i as f32 * 0.02, cy + j as f32 * 0.02, 0.05 + k as f32 * 0.02]);
                    }
                }
            }
        }
        let d = run(&pts, &PipelineParams::default()).unwrap();
        assert!(matches!(d.ground, GroundSurface::Zones(_)));
        assert_eq!(d.clusters.len(), 2, "{:?}", d.obstacles);
        assert!(d.obstacles.iter().all(|o| o.min[2] > 0.0));
        assert!(!d.hazard_cloud.is_empty() && d.hazard_cloud.iter().all(|q| q[2] < -0.2 && (1.0..1.3).contains(&q[0])));
        assert!(d.plane_inliers > 1000 && d.plane.is_none());
    }
}
