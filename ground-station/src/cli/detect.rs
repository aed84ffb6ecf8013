//! `ground-station detect`: runs the detection pipeline on a PCD file.
//!
//! A PCD from a camera or from PCL is in the camera's optical frame (x right,
//! y down, z forward), so that is the default frame, with defaults that fit
//! it: pass-through on depth (z) and no prior on the ground's normal (PCL's
//! plain plane model). `--frame rover` moves the points into the rover frame
//! (x forward, y left, z up) with the camera's mount (`--camera-height`,
//! `--camera-pitch`, `--camera-roll`) and uses the rover defaults: pass-through
//! ahead (x), ground normal near +z. The output says which frame it assumed,
//! and warns when the result looks like the wrong one.

use std::path::PathBuf;

use anyhow::{bail, Context};
use serde_json::json;

use ground_station::pipeline::euclidean_clusters::NeighbourSearch;
use ground_station::pipeline::pass_through::{Axis, PassThroughParams};
use ground_station::pipeline::{Detection, GroundMethod, GroundSurface, Pipeline, PipelineParams, StageTimes};
use protocol::camera::Extrinsics;
use protocol::pcd;

/// Arguments of `ground-station detect`. Unset options keep the values of
/// `--params`, whose unset values keep the defaults of `--frame`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The PCD file (ascii, binary or binary_compressed), in the camera's optical frame.
    pub file: PathBuf,
    /// Frame the pipeline runs in: `camera` (the file's own; pass-through on z, no
    /// ground prior) or `rover` (moved by the camera's mount; pass-through on x, ground near +z).
    #[arg(long, value_enum, default_value_t = Frame::Camera)]
    pub frame: Frame,
    /// `--frame rover`: camera height above the ground (m).
    #[arg(long, default_value_t = Extrinsics::default().height_m)]
    pub camera_height: f32,
    /// `--frame rover`: downward tilt of the camera (degrees).
    #[arg(long, default_value_t = Extrinsics::default().pitch_rad.to_degrees())]
    pub camera_pitch: f32,
    /// `--frame rover`: roll of the camera about its optical axis (degrees, clockwise seen from behind).
    #[arg(long, default_value_t = 0.0)]
    pub camera_roll: f32,
    /// TOML file with `PipelineParams` (`ground = "zones"|"plane"`, [pass], [voxel],
    /// [ransac], [zones], [cluster]; `up_axis = "none"` for no ground prior); flags override it.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Pass-through limits, AXIS:MIN:MAX in metres (e.g. z:0:2).
    #[arg(long, value_parser = parse_pass)]
    pub pass: Option<PassThroughParams>,
    /// Voxel leaf size (m).
    #[arg(long)]
    pub leaf: Option<f32>,
    /// Ground: `zones` (the rover frame's default: ramps and hills are ground) or
    /// `plane` (the camera frame's default: one RANSAC plane, as PCL).
    #[arg(long, value_enum)]
    pub ground: Option<GroundArg>,
    /// RANSAC inlier distance (m).
    #[arg(long)]
    pub plane_dist: Option<f32>,
    /// RANSAC maximum iterations.
    #[arg(long)]
    pub plane_iters: Option<u32>,
    /// Prior on the ground normal, X,Y,Z (e.g. 0,0,1 in the rover frame), or `none`.
    /// PCD files from PCL are in the camera frame, where `none` reproduces PCL.
    #[arg(long, value_parser = parse_up)]
    pub up: Option<Up>,
    /// Cluster tolerance (m).
    #[arg(long)]
    pub cluster_tol: Option<f32>,
    /// Minimum cluster size (points).
    #[arg(long)]
    pub cluster_min: Option<usize>,
    /// Maximum cluster size (points); larger clusters are reported as oversized.
    #[arg(long)]
    pub cluster_max: Option<usize>,
    /// Neighbour search of the clustering: grid or kd-tree.
    #[arg(long, value_parser = parse_search)]
    pub search: Option<NeighbourSearch>,
    /// RANSAC seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run the pipeline N times and report median stage times.
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Worker threads (1 = single-threaded; 0 = one per core).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print one JSON object instead of a table: the fields of the PCL harness
    /// (scripts/pcl-harness), plus the frame and the obstacles (box, centroid, nearest distance).
    #[arg(long)]
    pub json: bool,
    /// Write each cluster as a binary PCD into this directory.
    #[arg(long)]
    pub write_clusters: Option<PathBuf>,
}

/// The frame `detect` runs the pipeline in.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    Camera,
    Rover,
}

impl Frame {
    fn name(self) -> &'static str {
        match self {
            Frame::Camera => "camera",
            Frame::Rover => "rover",
        }
    }

    /// The parameters that fit the frame, before `--params` and the flags.
    fn defaults(self) -> PipelineParams {
        match self {
            Frame::Rover => PipelineParams::default(),
            Frame::Camera => {
                let mut p = PipelineParams::default();
                p.pass.axis = Axis::Z;
                p.ground = GroundMethod::Plane;
                p.ransac.up_axis = None;
                p
            }
        }
    }
}

/// Value of `--ground`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroundArg {
    Zones,
    Plane,
}

/// Value of `--up`.
#[derive(Debug, Clone, Copy)]
pub struct Up(pub Option<[f32; 3]>);

fn parse_pass(s: &str) -> Result<PassThroughParams, String> {
    let parts: Vec<&str> = s.split(':').collect();
    let [axis, min, max] = parts.as_slice() else { return Err(format!("{s:?} is not AXIS:MIN:MAX")) };
    let num = |v: &str| v.parse::<f32>().map_err(|_| format!("{v:?} in {s:?} is not a number"));
    Ok(PassThroughParams { axis: axis.parse::<Axis>()?, min: num(min)?, max: num(max)? })
}

fn parse_up(s: &str) -> Result<Up, String> {
    if s.eq_ignore_ascii_case("none") {
        return Ok(Up(None));
    }
    let v: Vec<f32> = s.split(',').map(|t| t.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|_| format!("{s:?} is not X,Y,Z or none"))?;
    match v.as_slice() {
        [x, y, z] => Ok(Up(Some([*x, *y, *z]))),
        _ => Err(format!("{s:?} is not X,Y,Z or none")),
    }
}

fn parse_search(s: &str) -> Result<NeighbourSearch, String> {
    match s {
        "grid" => Ok(NeighbourSearch::Grid),
        "kd-tree" | "kdtree" => Ok(NeighbourSearch::KdTree),
        _ => Err(format!("{s:?} is not grid or kd-tree")),
    }
}

impl Args {
    fn pipeline_params(&self) -> anyhow::Result<PipelineParams> {
        let defaults = self.frame.defaults();
        let mut p = match &self.params {
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                let file: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
                // What the file leaves out keeps the frame's default, not the rover's.
                let mut merged = toml::Table::try_from(defaults).context("pipeline defaults as TOML")?;
                merge(&mut merged, file);
                toml::Value::Table(merged).try_into().with_context(|| format!("parsing {}", path.display()))?
            }
            None => defaults,
        };
        if let Some(v) = self.pass {
            p.pass = v;
        }
        if let Some(v) = self.leaf {
            p.voxel.leaf = v;
        }
        if let Some(v) = self.ground {
            p.ground = match v {
                GroundArg::Zones => GroundMethod::Zones,
                GroundArg::Plane => GroundMethod::Plane,
            };
        }
        if let Some(v) = self.plane_dist {
            p.ransac.distance = v;
        }
        if let Some(v) = self.plane_iters {
            p.ransac.max_iterations = v;
        }
        if let Some(Up(v)) = self.up {
            p.ransac.up_axis = v;
        }
        if let Some(v) = self.cluster_tol {
            p.cluster.tolerance = v;
        }
        if let Some(v) = self.cluster_min {
            p.cluster.min_size = v;
        }
        if let Some(v) = self.cluster_max {
            p.cluster.max_size = v;
        }
        if let Some(v) = self.search {
            p.cluster.search = v;
        }
        if let Some(v) = self.seed {
            p.ransac.seed = v;
        }
        // Checked once, by Pipeline::new.
        Ok(p)
    }
}

/// Overlays `top` on `base`, table by table.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// What in a result suggests the frame (or the parameters) do not fit the cloud.
fn warnings(det: &Detection, finite: usize, frame: Frame) -> Vec<String> {
    let mut w = Vec::new();
    if det.after_pass * 2 < finite {
        w.push(format!(
            "the pass-through kept {} of {finite} points: is the {} frame right for this file (--frame), and its pass-through axis?",
            det.after_pass,
            frame.name()
        ));
    }
    // A ground plane holding under a fifth of the voxels is more likely a wall or a box face.
    if det.after_voxel > 0 && det.plane_inliers * 5 < det.after_voxel {
        w.push(format!(
            "the ground plane holds only {} of {} voxels: it may not be the ground (check --frame, --up)",
            det.plane_inliers, det.after_voxel
        ));
    }
    w
}

/// PCL harness's median: the upper middle element.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs `ground-station detect`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let params = args.pipeline_params()?;
    let bytes = std::fs::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let mut cloud = pcd::parse(&bytes).with_context(|| format!("{}", args.file.display()))?;
    if args.frame == Frame::Rover {
        let mount = Extrinsics {
            height_m: args.camera_height,
            pitch_rad: args.camera_pitch.to_radians(),
            roll_rad: args.camera_roll.to_radians(),
            ..Extrinsics::default()
        };
        mount.validate().context("--camera-height / --camera-pitch / --camera-roll")?;
        mount.to_rover_frame(&mut cloud.points);
    }
    let finite = cloud.points.iter().filter(|p| p.iter().all(|v| v.is_finite())).count();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build().context("building the thread pool")?;
    let (det, times) = pool.install(|| -> anyhow::Result<(Detection, Vec<StageTimes>)> {
        let mut pipeline = Pipeline::new(params).context("invalid pipeline parameters")?;
        let mut times = Vec::with_capacity(args.repeat);
        let mut last = None;
        for _ in 0..args.repeat {
            let d = pipeline.run(&cloud.points).with_context(|| format!("{}", args.file.display()))?;
            times.push(d.timings);
            last = Some(d);
        }
        Ok((last.expect("repeat ≥ 1"), times))
    })?;
    let med = StageTimes {
        pass: median(times.iter().map(|t| t.pass).collect()),
        voxel: median(times.iter().map(|t| t.voxel).collect()),
        ransac: median(times.iter().map(|t| t.ransac).collect()),
        cluster: median(times.iter().map(|t| t.cluster).collect()),
        total: median(times.iter().map(|t| t.total).collect()),
    };
    if let Some(dir) = &args.write_clusters {
        write_clusters(dir, &det)?;
    }
    for w in warnings(&det, finite, args.frame) {
        eprintln!("warning: {}: {w}", args.file.display());
    }
    let pass = params.pass;
    let prior = match (params.ground, params.ransac.up_axis) {
        (GroundMethod::Zones, _) => format!("ground in {} m zones, slopes up to {}°", params.zones.zone_m, params.zones.max_slope_deg),
        (GroundMethod::Plane, Some(a)) => format!("ground plane, normal within {}° of ({}, {}, {})", params.ransac.max_tilt_deg, a[0], a[1], a[2]),
        (GroundMethod::Plane, None) => "ground plane, no prior".into(),
    };
    let ground_zones = match &det.ground {
        GroundSurface::Zones(z) => Some(z.ground_zones()),
        _ => None,
    };
    let frame = format!("{} (pass-through {:?} {}..{} m, {prior})", args.frame.name(), pass.axis, pass.min, pass.max);
    let sizes: Vec<usize> = det.clusters.iter().map(|c| c.len()).collect();
    let oversized: Vec<usize> = det.oversized.iter().map(|c| c.len()).collect();
    if args.json {
        let obstacles: Vec<_> = det
            .obstacles
            .iter()
            .map(|o| json!({"points": o.points, "centroid": o.centroid, "min": o.min, "max": o.max, "nearest_m": o.nearest_m}))
            .collect();
        let v = json!({
            "frame": args.frame.name(),
            "points_in": det.points_in,
            "after_pass": det.after_pass,
            "after_voxel": det.after_voxel,
            "plane_inliers": det.plane_inliers,
            "obstacle_points": det.obstacle_points,
            "clusters": det.clusters.len(),
            "cluster_sizes": sizes,
            "oversized_sizes": oversized,
            "plane": det.plane,
            "ground": match params.ground { GroundMethod::Zones => "zones", GroundMethod::Plane => "plane" },
            "ground_zones": ground_zones,
            "hazard_points": det.hazard_cloud.len(),
            "obstacles": obstacles,
            "median_ms": {"pass": med.pass, "voxel": med.voxel, "ransac": med.ransac, "cluster": med.cluster, "total": med.total},
        });
        println!("{v}");
    } else {
        println!("{}", args.file.display());
        println!("  frame            {frame}");
        println!("  points in        {:>8}", det.points_in);
        println!("  after pass       {:>8}", det.after_pass);
        println!("  after voxel      {:>8}", det.after_voxel);
        println!("  ground voxels    {:>8}", det.plane_inliers);
        println!("  obstacle points  {:>8}", det.obstacle_points);
        match (det.plane, ground_zones) {
            (_, Some(n)) => println!("  ground           {n} zones, {} hazard points below it", det.hazard_cloud.len()),
            (Some(p), None) => println!("  plane            {:.4}x {:+.4}y {:+.4}z {:+.4} = 0", p[0], p[1], p[2], p[3]),
            (None, None) => println!("  plane            none found"),
        }
        println!("  clusters         {:>8}  sizes {sizes:?}{}", det.clusters.len(), if oversized.is_empty() { String::new() } else { format!(", oversized {oversized:?}") });
        println!("  median ms over {} run(s): pass {:.3}  voxel {:.3}  ransac {:.3}  cluster {:.3}  total {:.3}", args.repeat, med.pass, med.voxel, med.ransac, med.cluster, med.total);
        for (i, o) in det.obstacles.iter().enumerate() {
            println!(
                "  obstacle {i:>3}: {:>6} pts  centroid ({:.3}, {:.3}, {:.3})  box ({:.3}, {:.3}, {:.3})..({:.3}, {:.3}, {:.3})  nearest {:.3} m",
                o.points, o.centroid[0], o.centroid[1], o.centroid[2], o.min[0], o.min[1], o.min[2], o.max[0], o.max[1], o.max[2], o.nearest_m
            );
        }
    }
    Ok(())
}

fn write_clusters(dir: &std::path::Path, det: &Detection) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let named = det.clusters.iter().enumerate().map(|(i, c)| (format!("cluster_{i:03}.pcd"), c));
    let over = det.oversized.iter().enumerate().map(|(i, c)| (format!("oversized_{i:03}.pcd"), c));
    for (name, idx) in named.chain(over) {
        let points = idx.iter().map(|&i| det.obstacle_cloud[i as usize]).collect();
        let mut buf = Vec::new();
        pcd::write_pcd_binary(&pcd::PointCloud::unorganized(points), &mut buf);
        let path = dir.join(name);
        std::fs::write(&path, buf).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
