//! Per-stage timings of the pipeline on the real clouds (a benchmark, not a test):
//! `cargo bench -p ground-station --bench stages`. Prints medians of N runs.

use std::time::Instant;

use ground_station::pipeline::euclidean_clusters::{euclidean_clusters, ClusterParams, ClusterScratch, NeighbourSearch};
use ground_station::pipeline::pass_through::{pass_through, Axis, PassThroughParams};
use ground_station::pipeline::ransac_plane::{ransac_plane, RansacParams};
use ground_station::pipeline::voxel_grid::{pass_through_voxel_grid, voxel_grid, VoxelGridParams, VoxelScratch};

fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let a = Instant::now();
            f();
            a.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    // Single-threaded, like the speed target (the voxel grid splits work on a larger pool).
    rayon::ThreadPoolBuilder::new().num_threads(1).build_global().expect("rayon pool");
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/pcl");
    let runs = 60;
    for name in ["table_scene_mug_stereo_textured", "milk_cartoon_all_small_clorox", "frame_20121214T142255.814212"] {
        let bytes = std::fs::read(format!("{dir}/{name}.pcd")).expect("cloud");
        let cloud = protocol::pcd::parse(&bytes).expect("parse").points;
        let pass = PassThroughParams { axis: Axis::Z, min: 0.0, max: 2.0 };
        let vp = VoxelGridParams { leaf: 0.01, min_points_per_voxel: 0 };
        let (mut passed, mut vox) = (Vec::new(), Vec::new());
        let mut vs = VoxelScratch::default();
        let t_pass = median_ms(runs, || {
            pass_through(&cloud, &pass, &mut passed);
        });
        let bounds = pass_through(&cloud, &pass, &mut passed);
        let t_vox = median_ms(runs, || voxel_grid(&passed, bounds, &vp, &mut vs, &mut vox).unwrap());
        let t_fused = median_ms(runs, || {
            pass_through_voxel_grid(&cloud, &pass, &vp, &mut vs, &mut vox).unwrap();
        });
        let rp = RansacParams { distance: 0.01, max_iterations: 1000, up_axis: None, ..Default::default() };
        let t_ransac = median_ms(runs, || {
            ransac_plane(&vox, &rp).unwrap();
        });
        let fit = ransac_plane(&vox, &rp).unwrap();
        let mut ground = vec![false; vox.len()];
        fit.inliers.iter().for_each(|&i| ground[i as usize] = true);
        let obst: Vec<[f32; 3]> = vox.iter().zip(&ground).filter(|(_, &g)| !g).map(|(p, _)| *p).collect();
        let mut cs = ClusterScratch::default();
        let mut t_cluster = Vec::new();
        for search in [NeighbourSearch::Grid, NeighbourSearch::KdTree] {
            let cp = ClusterParams { tolerance: 0.02, min_size: 100, max_size: 25000, search };
            t_cluster.push(median_ms(runs, || {
                euclidean_clusters(&obst, &cp, &mut cs).unwrap();
            }));
        }
        println!(
            "{name}: pass {t_pass:.3}  voxel {t_vox:.3}  fused pass+voxel {t_fused:.3}  ransac {t_ransac:.3}  cluster grid {:.3} / kd-tree {:.3}  (ms, median of {runs}; {} → {} → {} obstacle pts)",
            t_cluster[0], t_cluster[1], passed.len(), vox.len(), obst.len()
        );
    }
}
