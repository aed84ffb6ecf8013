//! Detection scored against ground truth: the simulator's worlds, whose
//! virtual D435 labels every pixel (ground, below the ground, step, which
//! obstacle), run through the station's pipeline with each ground method on
//! the very same frames.
//!
//! The rover follows a scripted drive (towards the goal at a constant speed,
//! ending at the goal, when it comes within `stop_short_m` of an obstacle or a
//! hole, or after `max_frames`), so every method sees the same frames whatever
//! it would have decided. Per world and method ([`Scores`]):
//!
//! - point level, over the points the pipeline keeps: ground precision /
//!   recall / F1, and obstacle precision / recall / F1 (an obstacle point is one
//!   the planner acts on: in a cluster, within its height band);
//! - obstacle level: obstacles at least 10 cm tall, seen within 3 m in at least
//!   as many voxels as the smallest cluster the pipeline reports, that were
//!   found; and the reported obstacles within 3 m that are real;
//! - frames with a false obstacle in the rover's corridor;
//! - each hole (ditch, drop-off): the distance at which it was first seen
//!   below the ground, against the rover's stopping distance;
//! - pipeline time per frame;
//! - obstacle tracking, fed each method's clusters as the station feeds it
//!   (`tracking`): velocity error, moving/stationary labels, id switches,
//!   false tracks, time per frame.
//!
//! Climbable steps count as ground, higher ones as obstacles (the rover's
//! `max_step_m`). `export` writes the scored points with their truth, for
//! other methods (`scripts/patchwork-eval.sh`) to be scored on the same frames.

mod export;
pub mod scores;
pub mod tracking;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use protocol::camera::{deproject_with_pixels, DepthImage, RangeLimits};
use protocol::messages::Twist;
use rover_sim::collision::{hole_distance, prim_distance};
use rover_sim::kinematics::wrap_angle;
use rover_sim::render::{LABEL_DROP, LABEL_GROUND, LABEL_OBSTACLE0, LABEL_STEP};
use rover_sim::world::World;
use rover_sim::{Sim, SimConfig};

use crate::pipeline::{GroundMethod, Pipeline, PipelineError, PipelineParams};
use crate::planner::{height_above_ground, PlannerParams};
pub use export::Exporter;
pub use scores::{HazardScore, Prf, Scores};
pub use tracking::TrackingScores;

/// How `eval` runs.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub width: u32,
    pub height: u32,
    pub fps: f32,
    /// Frames per world at most.
    pub max_frames: usize,
    /// Speed of the scripted drive (m/s).
    pub speed_mps: f32,
    /// The drive ends when the footprint comes this close to an obstacle or a hole
    /// (m): the planner's stop distance, closer than which it does not drive.
    pub stop_short_m: f32,
    /// Pipeline parameters; each method runs them with its own `ground`.
    pub pipeline: PipelineParams,
    pub planner: PlannerParams,
    pub methods: Vec<GroundMethod>,
    pub tracker: crate::tracker::TrackerParams,
    /// Write the scored frames here (see [`Exporter`]).
    pub export: Option<PathBuf>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            width: 848,
            height: 480,
            fps: 15.0,
            max_frames: 150,
            speed_mps: 0.4,
            stop_short_m: 0.2,
            pipeline: PipelineParams::default(),
            planner: PlannerParams::default(),
            methods: vec![GroundMethod::Zones, GroundMethod::Plane],
            tracker: Default::default(),
            export: None,
        }
    }
}

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("world {0}")]
    Sim(#[from] rover_sim::SimError),
    #[error("pipeline: {0}")]
    Pipeline(#[from] PipelineError),
    #[error("deprojecting a frame: {0}")]
    Camera(#[from] protocol::camera::CameraError),
    #[error("export to {path}: {source}")]
    Export { path: PathBuf, source: std::io::Error },
}

/// The name a method goes by in tables and JSON.
pub fn method_name(m: GroundMethod) -> &'static str {
    match m {
        GroundMethod::Zones => "zones",
        GroundMethod::Plane => "plane",
    }
}

/// Truth of one scored point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Truth {
    Ground,
    Below,
    /// Obstacle number: the world's obstacle index, or `1000 + step index` for a step too high to climb.
    Obstacle(u32),
    /// A step's pixel, until it is known which step and whether the rover climbs it.
    Step,
}

/// What a method made of one voxel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Class {
    Ground,
    /// Non-ground the planner acts on (in a cluster, within its height band).
    Obstacle,
    Other,
}

/// Runs one world for every method in `opts`; `on_frame` is called once per frame.
pub fn eval_world(world: &World, opts: &EvalOptions, exporter: Option<&mut Exporter>, on_frame: &mut dyn FnMut()) -> Result<Vec<Scores>, EvalError> {
    let mut cfg = SimConfig::default();
    cfg.camera.width = opts.width;
    cfg.camera.height = opts.height;
    cfg.camera.fps = opts.fps;
    let mut sim = Sim::new(world.clone(), cfg)?;
    let intr = sim.intrinsics();
    let extr = cfg.camera.extrinsics;
    let spec = cfg.rover;
    let mut methods: Vec<(GroundMethod, Pipeline)> = Vec::new();
    for &m in &opts.methods {
        methods.push((m, Pipeline::new(PipelineParams { ground: m, ..opts.pipeline })?));
    }
    let mut scores: Vec<Scores> = opts.methods.iter().map(|&m| Scores { method: method_name(m).into(), ..Default::default() }).collect();
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); methods.len()];
    let mut trackers: Vec<tracking::TrackingEval> = methods.iter().map(|_| tracking::TrackingEval::new(opts.tracker)).collect();
    let start = [world.start.x, world.start.y, world.start.yaw_deg.to_radians()];
    let moving_world = world.obstacles.iter().any(|o| o.path.is_some());
    let pp = &opts.planner;
    // Stopping from top speed: latency (a frame) and reaction, braking, and the stop distance kept.
    let reaction = 1.0 / opts.fps + pp.reaction_s;
    let stopping = pp.max_linear_mps * reaction + pp.max_linear_mps.powi(2) / (2.0 * pp.decel_mps2) + pp.stop_distance_m;
    for s in &mut scores {
        s.hazards = (0..world.ground.holes.len())
            .map(|hole| HazardScore { hole, first_detected_m: None, stopping_distance_m: stopping, in_time: false })
            .collect();
    }
    let (mut depth, mut labels) = (Vec::new(), Vec::new());
    let (mut points, mut pixels, mut truth): (Vec<[f32; 3]>, Vec<u32>, Vec<Truth>) = (Vec::new(), Vec::new(), Vec::new());
    let inv_leaf = 1.0 / opts.pipeline.voxel.leaf;
    let key = |p: &[f32; 3]| [(p[0] * inv_leaf).floor() as i32, (p[1] * inv_leaf).floor() as i32, (p[2] * inv_leaf).floor() as i32];
    let mut voxels: HashMap<[i32; 3], (Class, [u32; 3])> = HashMap::new();
    let half_width = pp.footprint_width_m / 2.0 + pp.margin_m;
    let mut exporter = exporter;
    for frame in 0..opts.max_frames {
        let pose = sim.attitude();
        sim.render(&mut depth, &mut labels);
        // Deproject as the station does, keeping each point's pixel for its label.
        let img = DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data: std::mem::take(&mut depth) };
        let deprojected = deproject_with_pixels(&img, &intr, RangeLimits::default(), 1, &mut points, &mut pixels);
        depth = img.data;
        deprojected?;
        let body = protocol::camera::Extrinsics { x_m: 0.0, y_m: 0.0, height_m: 0.0, roll_rad: pose.roll, pitch_rad: pose.pitch, yaw_rad: pose.yaw }.rotation();
        truth.clear();
        truth.extend(pixels.iter().map(|&i| match labels[i as usize] {
            LABEL_GROUND => Truth::Ground,
            LABEL_DROP => Truth::Below,
            LABEL_STEP => Truth::Step, // decided below, where the point lies
            l if l >= LABEL_OBSTACLE0 => Truth::Obstacle((l - LABEL_OBSTACLE0) as u32),
            _ => Truth::Below, // LABEL_NONE has no depth; never reached
        }));
        extr.to_rover_frame(&mut points);
        // World position of each point, for steps and holes.
        let world_xy = |p: &[f32; 3]| {
            let q = [0, 1].map(|i| body[i][0] * p[0] + body[i][1] * p[1] + body[i][2] * p[2]);
            [q[0] + pose.x, q[1] + pose.y]
        };
        for (q, t) in points.iter().zip(truth.iter_mut()).filter(|(_, t)| **t == Truth::Step) {
            let [x, y] = world_xy(q);
            let near = |s: &&rover_sim::world::Step| x >= s.min[0] - 0.02 && x <= s.max[0] + 0.02 && y >= s.min[1] - 0.02 && y <= s.max[1] + 0.02;
            *t = match world.ground.steps.iter().enumerate().find(|(_, s)| near(s)) {
                Some((k, s)) if s.height > spec.max_step_m => Truth::Obstacle(1000 + k as u32),
                _ => Truth::Ground,
            };
        }
        let obstacle_height = |k: u32| match k {
            k if k >= 1000 => world.ground.steps[(k - 1000) as usize].height,
            k => world.obstacles[k as usize].shape.prim(None).height,
        };
        let fp = sim.footprint();
        let (odom, now_s) = (sim.odometry(), sim.stats().sim_time_s);
        for (mi, (_, pipeline)) in methods.iter_mut().enumerate() {
            let det = pipeline.run(&points)?;
            times[mi].push(det.timings.total);
            trackers[mi].frame(&det, now_s, odom, start, world, sim.prims(), &extr, &intr, pp);
            let sc = &mut scores[mi];
            // Each voxel's class, and the truth of the points in it.
            voxels.clear();
            let band = |q: &[f32; 3]| {
                let h = height_above_ground(&det.ground, q, pp.ground.max_plane_offset_m);
                h >= pp.min_obstacle_height_m && h <= pp.max_obstacle_height_m
            };
            for q in det.ground_cloud.iter() {
                voxels.insert(key(q), (Class::Ground, [0; 3]));
            }
            for q in det.obstacle_cloud.iter().chain(&det.hazard_cloud) {
                voxels.insert(key(q), (Class::Other, [0; 3]));
            }
            let mut reported: Vec<(Vec<[i32; 3]>, f32)> = Vec::new();
            for c in det.oversized.iter().chain(&det.clusters) {
                let mut keys = Vec::new();
                let mut nearest = f32::INFINITY;
                for &i in c {
                    let q = det.obstacle_cloud[i as usize];
                    if band(&q) {
                        voxels.insert(key(&q), (Class::Obstacle, [0; 3]));
                        keys.push(key(&q));
                        nearest = nearest.min(q[0].hypot(q[1]));
                    }
                }
                if keys.len() >= pp.hit_points {
                    reported.push((keys, nearest));
                }
            }
            // Points: class from their voxel, truth from their label.
            let mut seen: HashMap<u32, bool> = HashMap::new();
            let mut near_voxels: HashMap<u32, std::collections::HashSet<[i32; 3]>> = HashMap::new();
            for (q, t) in points.iter().zip(&truth) {
                let Some(v) = voxels.get_mut(&key(q)) else { continue };
                sc.points += 1;
                v.1[match t {
                    Truth::Ground | Truth::Step => 0,
                    Truth::Below => 1,
                    Truth::Obstacle(_) => 2,
                }] += 1;
                sc.ground.add(*t == Truth::Ground, v.0 == Class::Ground);
                sc.obstacle.add(matches!(t, Truth::Obstacle(_)), v.0 == Class::Obstacle);
                if let Truth::Obstacle(k) = *t {
                    if q[0].hypot(q[1]) <= 3.0 && obstacle_height(k) >= 0.1 {
                        near_voxels.entry(k).or_default().insert(key(q));
                        *seen.entry(k).or_default() |= v.0 == Class::Obstacle;
                    }
                }
            }
            // Visible: as many voxels of it within 3 m as the smallest cluster the pipeline
            // reports (fewer is below its resolution, whatever the method).
            for (k, cells) in near_voxels {
                if cells.len() >= opts.pipeline.cluster.min_size {
                    sc.obstacles_visible += 1;
                    sc.obstacles_found += seen[&k] as u64;
                }
            }
            // A voxel is on a real obstacle if it or a neighbour holds obstacle points (the
            // flying pixels at an obstacle's edge are where the obstacle is), or if it is
            // mostly a hole's wall or floor: the rover must keep out of there too.
            let on_obstacle = |k: &[i32; 3]| {
                voxels.get(k).is_some_and(|v| v.1[1] * 2 > v.1.iter().sum::<u32>())
                    || (-1..=1).any(|a| (-1..=1).any(|b| (-1..=1).any(|c| voxels.get(&[k[0] + a, k[1] + b, k[2] + c]).is_some_and(|v| v.1[2] > 0))))
            };
            for (keys, nearest) in &reported {
                if *nearest <= 3.0 {
                    sc.clusters_reported += 1;
                    let real = keys.iter().filter(|k| on_obstacle(k)).count();
                    sc.clusters_true += (real * 2 >= keys.len()) as u64;
                }
            }
            // A false obstacle in the corridor the rover drives (as many voxels as block a heading).
            let false_in_corridor = voxels
                .iter()
                .filter(|(k, v)| {
                    let c = [(k[0] as f32 + 0.5) / inv_leaf, (k[1] as f32 + 0.5) / inv_leaf];
                    v.0 == Class::Obstacle && c[0] > 0.0 && c[0] <= pp.lookahead_m && c[1].abs() <= half_width && !on_obstacle(k)
                })
                .count();
            sc.false_obstacle_frames += (false_in_corridor >= pp.hit_points) as u64;
            // Holes seen below the ground.
            for hz in sc.hazards.iter_mut().filter(|hz| hz.first_detected_m.is_none()) {
                let hole = &world.ground.holes[hz.hole];
                let below = det
                    .obstacle_cloud
                    .iter()
                    .chain(&det.hazard_cloud)
                    .filter(|q| height_above_ground(&det.ground, q, pp.ground.max_plane_offset_m) < -opts.pipeline.zones.max_step_m)
                    .filter(|q| {
                        let [x, y] = world_xy(q);
                        x > hole.min[0] && x < hole.max[0] && y > hole.min[1] && y < hole.max[1]
                    })
                    .count();
                if below >= 3 {
                    let d = hole_distance(&fp, hole);
                    hz.first_detected_m = Some(d);
                    hz.in_time = d >= stopping;
                }
            }
            sc.frames += 1;
        }
        if let Some(ex) = exporter.as_deref_mut() {
            let kept: Vec<([f32; 3], u32)> = points
                .iter()
                .zip(&truth)
                .filter(|(q, _)| voxels.contains_key(&key(q)))
                .map(|(q, t)| (*q, match t { Truth::Ground | Truth::Step => 1, Truth::Below => 2, Truth::Obstacle(_) => 3 }))
                .collect();
            ex.frame(&world.name, frame, &kept)?;
        }
        on_frame();
        // The scripted drive: towards the goal, ending short of anything in the way.
        let goal = world.goal;
        let wp = sim.world_pose();
        let bearing = wrap_angle(((goal.y - wp.y_m).atan2(goal.x - wp.x_m) - wp.yaw_rad) as f64) as f32;
        let mut twist = Twist { linear_mps: opts.speed_mps * bearing.cos().max(0.0), angular_radps: (2.0 * bearing).clamp(-1.0, 1.0) };
        // Moving obstacles: wait while one is close (they pass), end only short of still ones.
        let clearance = |sim: &Sim, moving: bool| {
            let fp = sim.footprint();
            world.obstacles.iter().zip(sim.prims()).filter(|(o, _)| o.path.is_some() == moving).map(|(_, q)| prim_distance(&fp, q)).fold(f32::INFINITY, f32::min)
        };
        if moving_world && clearance(&sim, true) < opts.stop_short_m + 0.3 {
            twist = Twist::STOP;
        }
        sim.advance(1.0 / opts.fps as f64, twist);
        let st = sim.stats();
        let fp = sim.footprint();
        let near_still = if moving_world {
            clearance(&sim, false).min(world.ground.holes.iter().map(|h| hole_distance(&fp, h)).fold(f32::INFINITY, f32::min)) < opts.stop_short_m
        } else {
            st.min_clearance_m < opts.stop_short_m
        };
        if sim.is_finished() || st.fell || near_still {
            break;
        }
    }
    for ((s, t), tr) in scores.iter_mut().zip(&mut times).zip(trackers) {
        s.ms_per_frame = scores::median(t);
        s.tracking = tr.finish();
    }
    Ok(scores)
}

/// Runs `worlds` one after the other (see [`eval_world`]).
pub fn eval_worlds(worlds: &[World], opts: &EvalOptions, on_frame: &mut dyn FnMut(&str)) -> Result<Vec<(String, Vec<Scores>)>, EvalError> {
    let mut exporter = match &opts.export {
        // eval_world renders with the simulator's default camera mount.
        Some(dir) => Some(Exporter::create(dir, &SimConfig::default().camera.extrinsics)?),
        None => None,
    };
    let mut out = Vec::new();
    for w in worlds {
        let s = eval_world(w, opts, exporter.as_mut(), &mut || on_frame(&w.name))?;
        out.push((w.name.clone(), s));
    }
    if let Some(ex) = exporter {
        ex.finish()?;
    }
    Ok(out)
}

/// The directory an export goes to must be writable; named in errors.
pub(crate) fn export_error(path: &Path, source: std::io::Error) -> EvalError {
    EvalError::Export { path: path.to_path_buf(), source }
}

