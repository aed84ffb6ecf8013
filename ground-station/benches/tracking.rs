//! What tracking adds to a frame at 848×480 (a benchmark, not a test):
//! `cargo bench -p ground-station --bench tracking`. Renders a moving world
//! with the simulator's D435, runs the pipeline on each frame, then times the
//! tracking stage on that frame (measuring the clusters, then the filter) and
//! the pipeline itself as the anchor. Prints medians.

use std::time::Instant;

use ground_station::detect_and_plan::cluster_measurements;
use ground_station::pipeline::{Pipeline, PipelineParams};
use ground_station::planner::PlannerParams;
use ground_station::tracker::{Tracker, TrackerParams};
use protocol::camera::{deproject, DepthImage, RangeLimits};
use protocol::messages::Twist;
use rover_sim::world::World;
use rover_sim::{Sim, SimConfig};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let frames = 90;
    let (tracker_p, planner_p) = (TrackerParams::default(), PlannerParams::default());
    for name in ["pedestrians_crossing", "moving_box_clutter", "clutter"] {
        let mut sim = Sim::new(World::bundled(name).expect("bundled world"), SimConfig::default()).expect("sim");
        let (intr, mount) = (sim.intrinsics(), SimConfig::default().camera.extrinsics);
        let mut pipeline = Pipeline::new(PipelineParams::default()).expect("pipeline");
        let mut tracker = Tracker::new(tracker_p).expect("tracker");
        let (mut depth, mut labels, mut points) = (Vec::new(), Vec::new(), Vec::new());
        let (mut t_pipe, mut t_track, mut clusters) = (Vec::new(), Vec::new(), 0usize);
        for _ in 0..frames {
            sim.render(&mut depth, &mut labels);
            let img = DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data: std::mem::take(&mut depth) };
            deproject(&img, &intr, RangeLimits::default(), 1, &mut points).expect("deproject");
            depth = img.data;
            mount.to_rover_frame(&mut points);
            let t0 = Instant::now();
            let det = pipeline.run(&points).expect("pipeline");
            t_pipe.push(t0.elapsed().as_secs_f64() * 1e3);
            clusters += det.clusters.len();
            let (odom, now) = (sim.odometry(), sim.stats().sim_time_s);
            let t1 = Instant::now();
            let measured = cluster_measurements(&det, odom, &mount, &intr, &tracker_p, &planner_p);
            let m: Vec<_> = measured.into_iter().flatten().collect();
            tracker.update(now, &m);
            t_track.push(t1.elapsed().as_secs_f64() * 1e3);
            sim.advance(1.0 / 15.0, Twist { linear_mps: 0.3, angular_radps: 0.0 });
        }
        let (p, t) = (median(t_pipe), median(t_track));
        println!(
            "{name:22} {}x{}: tracking {t:.3} ms/frame (median of {frames}), pipeline {p:.2} ms; {:.1} clusters/frame, {} tracks at the end",
            intr.width,
            intr.height,
            clusters as f64 / frames as f64,
            tracker.tracks().len()
        );
    }
}
