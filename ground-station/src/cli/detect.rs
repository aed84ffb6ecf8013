//! `ground-station detect`: runs the detection pipeline on a PCD file.

use std::path::PathBuf;

use anyhow::{bail, Context};
use serde_json::json;

use ground_station::pipeline::euclidean_clusters::NeighbourSearch;
use ground_station::pipeline::pass_through::{Axis, PassThroughParams};
use ground_station::pipeline::{Detection, Pipeline, PipelineParams, StageTimes};
use protocol::pcd;

/// Arguments of `ground-station detect`. Unset options keep the values of
/// `--params` (or the rover defaults of `PipelineParams`).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The PCD file (ascii, binary or binary_compressed).
    pub file: PathBuf,
    /// TOML file with `PipelineParams` ([pass], [voxel], [ransac], [cluster]); flags override it.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Pass-through limits, AXIS:MIN:MAX in metres (e.g. z:0:2).
    #[arg(long, value_parser = parse_pass)]
    pub pass: Option<PassThroughParams>,
    /// Voxel leaf size (m).
    #[arg(long)]
    pub leaf: Option<f32>,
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
    /// Print one JSON object (the fields of shared/anchors/pcl_pipeline.cpp) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write each cluster as a binary PCD into this directory.
    #[arg(long)]
    pub write_clusters: Option<PathBuf>,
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
        let mut p = match &self.params {
            Some(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
            }
            None => PipelineParams::default(),
        };
        if let Some(v) = self.pass {
            p.pass = v;
        }
        if let Some(v) = self.leaf {
            p.voxel.leaf = v;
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
    let cloud = pcd::parse(&bytes).with_context(|| format!("{}", args.file.display()))?;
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
    let sizes: Vec<usize> = det.clusters.iter().map(|c| c.len()).collect();
    let oversized: Vec<usize> = det.oversized.iter().map(|c| c.len()).collect();
    if args.json {
        let v = json!({
            "points_in": det.points_in,
            "after_pass": det.after_pass,
            "after_voxel": det.after_voxel,
            "plane_inliers": det.plane_inliers,
            "obstacle_points": det.obstacle_points,
            "clusters": det.clusters.len(),
            "cluster_sizes": sizes,
            "oversized_sizes": oversized,
            "plane": det.plane,
            "median_ms": {"pass": med.pass, "voxel": med.voxel, "ransac": med.ransac, "cluster": med.cluster, "total": med.total},
        });
        println!("{v}");
    } else {
        println!("{}", args.file.display());
        println!("  points in        {:>8}", det.points_in);
        println!("  after pass       {:>8}", det.after_pass);
        println!("  after voxel      {:>8}", det.after_voxel);
        println!("  plane inliers    {:>8}", det.plane_inliers);
        println!("  obstacle points  {:>8}", det.obstacle_points);
        match det.plane {
            Some(p) => println!("  plane            {:.4}x {:+.4}y {:+.4}z {:+.4} = 0", p[0], p[1], p[2], p[3]),
            None => println!("  plane            none found"),
        }
        println!("  clusters         {:>8}  sizes {sizes:?}{}", det.clusters.len(), if oversized.is_empty() { String::new() } else { format!(", oversized {oversized:?}") });
        println!("  median ms over {} run(s): pass {:.3}  voxel {:.3}  ransac {:.3}  cluster {:.3}  total {:.3}", args.repeat, med.pass, med.voxel, med.ransac, med.cluster, med.total);
        for (i, o) in det.obstacles.iter().enumerate() {
            println!(
                "  obstacle {i:>3}: {:>6} pts  centroid ({:.3}, {:.3}, {:.3})  nearest {:.3} m",
                o.points, o.centroid[0], o.centroid[1], o.centroid[2], o.nearest_m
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
