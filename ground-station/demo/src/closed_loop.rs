//! One closed-loop run: pairs in a temp dir, serves on 127.0.0.1:0, runs the
//! rover agent's library (`rover_agent::link::run_agent`) with the sim camera
//! and sim drive over the real link, and reports the outcome. The simulation
//! runs lock-step (see `rover_sim`): the same world and seed give the same
//! outcome on every run and on any machine speed.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ground_station::dashboard::{Dashboard, DashboardConfig};
use ground_station::detect_and_plan::{DetectAndPlan, DetectAndPlanConfig};
use ground_station::foxglove_bridge::FoxgloveBridge;
use ground_station::link::pairing::pair;
use ground_station::link::{ProcessorFactory, Server, ServerConfig, ServerEvent};
use ground_station::planner::Plan;
use ground_station::processor::{Decision, FrameContext, FrameProcessor, ProcessError};
use protocol::messages::{Pose2D, SteerReason, Twist};
use rover_agent::drive::log::LogDrive;
use rover_agent::drive::sim::SimDrive;
use rover_agent::drive::tee::Tee;
use rover_agent::drive::DriveBackend;
use rover_agent::link::{run_agent, AgentError, AgentConfig};
use rover_agent::source::sim::SimCamera;
use rover_sim::render::NoiseParams;
use rover_sim::world::{Prim, World};
use rover_sim::{EndReason, Episode, SharedSim, Sim, SimCameraConfig, SimConfig, SimError, SimStats, SimTiming};
use serde::Serialize;

/// The simulated rover's id (its certificate, Hello and dashboard entry).
pub const SIM_ROVER: &str = "sim-rover";

/// Why a demo run could not run (its outcome, good or bad, is a [`DemoReport`]).
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("duration must be > 0 s (got {0})")]
    Duration(f64),
    #[error("world {world}: {source}")]
    Sim { world: String, source: SimError },
    #[error("{what}: {detail}")]
    Setup { what: &'static str, detail: String },
    #[error("rover agent: {0}")]
    Agent(AgentError),
}

fn setup(what: &'static str, e: impl std::fmt::Display) -> DemoError {
    DemoError::Setup { what, detail: e.to_string() }
}

/// Everything one demo run needs.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub world: World,
    pub width: u32,
    pub height: u32,
    pub fps: f32,
    /// Sim seconds before giving up.
    pub duration_s: f64,
    /// Pace frames to the wall clock.
    pub realtime: bool,
    pub lockstep: bool,
    /// The run ends when the rover has not moved for this long (sim s).
    pub still_for_s: f64,
    /// Wall-clock safety cap (s): a run that hangs ends with `end = "wall-limit"`.
    pub wall_limit_s: f64,
    pub noise: NoiseParams,
    /// Print each decision to stderr.
    pub trace: bool,
    /// Lock-step: how long the camera waits for the command on its frame before re-sending the instant (ms).
    pub lockstep_wait_ms: u64,
    /// Serve the station's dashboard here (loopback: the demo sets no token).
    pub dashboard: Option<SocketAddr>,
    /// Also write every applied command to this log drive file (JSON lines).
    pub drive_log: Option<PathBuf>,
    /// Serve the station's view to Foxglove here (loopback).
    pub foxglove: Option<SocketAddr>,
}

impl DemoOptions {
    pub fn new(world: World) -> Self {
        DemoOptions {
            world,
            width: 848,
            height: 480,
            fps: 15.0,
            duration_s: 120.0,
            realtime: false,
            lockstep: true,
            still_for_s: 4.0,
            wall_limit_s: 900.0,
            noise: NoiseParams::default(),
            trace: false,
            lockstep_wait_ms: SimTiming::default().lockstep_wait_ms,
            dashboard: None,
            drive_log: None,
            foxglove: None,
        }
    }
}

/// Percentiles of capture → command latency (ms).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct LatencyMs {
    pub p50: f64,
    pub p99: f64,
}

/// The summary of one run (`--json` prints it).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DemoReport {
    pub world: String,
    /// Frames the station processed.
    pub frames: u64,
    /// Processed frames per wall-clock second.
    pub fps: f64,
    /// Capture → command issued, measured by the station over the link.
    pub latency_ms: LatencyMs,
    pub collisions: u32,
    pub fell: bool,
    pub reached_goal: bool,
    /// Sim seconds from the first step to the goal.
    pub time_to_goal_s: Option<f64>,
    /// Smallest footprint-to-obstacle distance (m).
    pub min_clearance_m: f32,
    pub sim_time_s: f64,
    pub wall_s: f64,
    pub distance_m: f64,
    /// Final world pose [x, y, yaw].
    pub final_pose: [f32; 3],
    /// Why the run ended: goal, stopped, fell, duration, wall-limit, agent-ended.
    pub end: String,
    /// Frames where lock-step held sim time (no command in time).
    pub lockstep_holds: u64,
    /// The last command reason the station gave.
    pub last_reason: Option<String>,
}

/// What the live view draws.
pub struct Snapshot<'a> {
    pub world: &'a World,
    pub pose: Pose2D,
    pub trail: &'a [[f32; 2]],
    pub prims: &'a [Prim],
    pub stats: SimStats,
    pub applied: Twist,
    pub plan: Option<&'a Plan>,
    /// Detected obstacles: world-frame centroids and half extents.
    pub detected: &'a [([f32; 2], [f32; 2])],
    pub frames: u64,
    pub fps: f64,
    pub latency: LatencyMs,
    /// Where the dashboard is served, if it is.
    pub dashboard: Option<SocketAddr>,
}

/// What the station's processor last decided, for the view.
#[derive(Default)]
struct StationView {
    plan: Option<Plan>,
    detected: Vec<([f32; 2], [f32; 2])>,
}

/// DetectAndPlan plus a copy of each result for the live view.
struct ViewedProcessor {
    inner: DetectAndPlan,
    view: Arc<Mutex<StationView>>,
    start: [f32; 3],
    trace: bool,
}

impl FrameProcessor for ViewedProcessor {
    fn process(&mut self, frame: &protocol::messages::CloudFrame, ctx: &FrameContext) -> Result<Decision, ProcessError> {
        let d = self.inner.process(frame, ctx)?;
        let r = self.inner.report();
        let odom = frame.odometry.unwrap_or_default();
        let detected = r
            .obstacles
            .iter()
            .map(|r| {
                let o = &r.obstacle;
                let c = odom_to_world(self.start, odom, [o.centroid[0], o.centroid[1]]);
                (c, [(o.max[0] - o.min[0]) / 2.0, (o.max[1] - o.min[1]) / 2.0])
            })
            .collect();
        if self.trace {
            if let Some(p) = &r.plan {
                eprintln!(
                    "frame {:4} odom ({:+.2}, {:+.2}, {:+4.0}°) {:?} v {:+.2} w {:+.2} heading {:?} aim {:+.0}° clear {:.2} obstacles {} points {} plane {:?}",
                    frame.sequence,
                    odom.x_m,
                    odom.y_m,
                    odom.yaw_rad.to_degrees(),
                    p.reason,
                    p.twist.linear_mps,
                    p.twist.angular_radps,
                    p.heading_rad.map(|h| (h.to_degrees() * 10.0).round() / 10.0),
                    p.aim_rad.to_degrees(),
                    p.clearance_m,
                    r.obstacles.len(),
                    r.points,
                    r.plane.map(|q| q.map(|v| (v * 1000.0).round() / 1000.0)),
                );
                for m in &r.moving {
                    eprintln!(
                        "           track {} at ({:+.2}, {:+.2}) moving ({:+.2}, {:+.2}) m/s r {:.2}",
                        m.track_id, m.position[0], m.position[1], m.velocity[0], m.velocity[1], m.radius_m
                    );
                }
            }
        }
        if let Ok(mut v) = self.view.lock() {
            v.plan = r.plan.clone();
            v.detected = detected;
        }
        Ok(d)
    }

    fn set_goal(&mut self, goal: Option<[f32; 2]>) -> bool {
        self.inner.set_goal(goal)
    }
}

/// A rover-frame point seen at odometry pose `odom` in world coordinates (start = [x, y, yaw]).
fn odom_to_world(start: [f32; 3], odom: Pose2D, p: [f32; 2]) -> [f32; 2] {
    // The odometry frame is the body frame at the start pose.
    Pose2D { x_m: start[0], y_m: start[1], yaw_rad: start[2] }.to_odom(odom.to_odom(p))
}

pub use ground_station::live::percentile;

/// The station's processor settings for a simulated rover.
pub fn station_config(sim: &Sim) -> DetectAndPlanConfig {
    let cfg = sim.config();
    let mut c = DetectAndPlanConfig::default();
    c.planner.footprint_length_m = cfg.rover.length_m;
    c.planner.footprint_width_m = cfg.rover.width_m;
    c.planner.max_linear_mps = c.planner.max_linear_mps.min(cfg.rover.max_linear_mps);
    c.planner.max_angular_radps = c.planner.max_angular_radps.min(cfg.rover.max_angular_radps);
    c.planner.decel_mps2 = c.planner.decel_mps2.min(cfg.rover.max_linear_accel_mps2);
    c.planner.goal = Some(sim.goal_in_odometry());
    c.planner.ground.camera_xy_m = [cfg.camera.extrinsics.x_m, cfg.camera.extrinsics.y_m];
    if cfg.timing.lockstep {
        // In sim time a command acts one frame after its frame (see rover_sim).
        c.fixed_latency_s = Some(1.0 / cfg.camera.fps);
    }
    c
}

/// Runs one closed-loop simulation over the real link; `view` is called about 10 times a second.
pub fn run_demo(opts: &DemoOptions, mut view: Option<&mut dyn FnMut(&Snapshot)>) -> Result<DemoReport, DemoError> {
    if !(opts.duration_s.is_finite() && opts.duration_s > 0.0) {
        return Err(DemoError::Duration(opts.duration_s));
    }
    let sim_cfg = SimConfig {
        camera: SimCameraConfig { width: opts.width, height: opts.height, fps: opts.fps, noise: opts.noise, ..Default::default() },
        timing: SimTiming { lockstep: opts.lockstep, realtime: opts.realtime, lockstep_wait_ms: opts.lockstep_wait_ms },
        // The sim decides when the run is over (in sim time), so the outcome is reproducible.
        episode: Episode { end_at_goal: true, max_time_s: Some(opts.duration_s), still_for_s: Some(opts.still_for_s) },
        ..Default::default()
    };
    let sim = Sim::new(opts.world.clone(), sim_cfg).map_err(|source| DemoError::Sim { world: opts.world.name.clone(), source })?;
    let station_cfg = station_config(&sim);
    // Validate once here, so the factory below cannot fail.
    DetectAndPlan::new(station_cfg).map_err(|e| setup("station processor config", e))?;
    let handle = SharedSim::new(sim);
    let camera = SimCamera::new(handle.clone());
    let drive: Box<dyn DriveBackend> = match &opts.drive_log {
        Some(path) => Box::new(Tee { first: SimDrive::new(handle.clone()), second: LogDrive::open(path).map_err(|e| setup("--drive-log", e))? }),
        None => Box::new(SimDrive::new(handle.clone())),
    };
    let dir = tempfile::tempdir().map_err(|e| setup("temp dir for pairing", e))?;
    let paired = pair(dir.path(), "station", SIM_ROVER).map_err(|e| setup("pairing", e))?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| setup("tokio runtime", e))?;
    let w = &opts.world;
    let start = [w.start.x, w.start.y, w.start.yaw_deg.to_radians()];
    let station_view = Arc::new(Mutex::new(StationView::default()));
    let sv = station_view.clone();
    let trace = opts.trace;
    let factory: ProcessorFactory = Arc::new(move |_hello| {
        let inner = DetectAndPlan::new(station_cfg).expect("station config validated before the server started");
        Box::new(ViewedProcessor { inner, view: sv.clone(), start, trace })
    });
    rt.block_on(async {
        let mut server_cfg = ServerConfig::new(paired.station.clone());
        server_cfg.listen = SocketAddr::from(([127, 0, 0, 1], 0));
        let server = Server::start(server_cfg, factory).await.map_err(|e| setup("starting the station", e))?;
        let mut events = server.subscribe();
        let dashboard = match opts.dashboard {
            Some(listen) => {
                let cfg = DashboardConfig { listen, ..DashboardConfig::default() };
                cfg.validate().map_err(|e| setup("dashboard", e))?;
                let d = Dashboard::start(&cfg, None, server.live().clone()).await.map_err(|e| setup("dashboard", e))?;
                eprintln!("dashboard http://{}/", d.local_addr());
                Some(d)
            }
            None => None,
        };
        let dashboard_addr = dashboard.as_ref().map(Dashboard::local_addr);
        let foxglove = match opts.foxglove {
            Some(listen) => {
                let b = FoxgloveBridge::start(Some(listen), None).await.map_err(|e| setup("foxglove", e))?;
                eprintln!("foxglove ws://{}:{}", listen.ip(), b.server_port().unwrap_or(0));
                server.live().add_sink(b.clone());
                Some(b)
            }
            None => None,
        };
        let latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
        let last_reason = Arc::new(Mutex::new(None::<SteerReason>));
        let (lat, lr) = (latencies.clone(), last_reason.clone());
        let collector = tokio::spawn(async move {
            loop {
                match events.recv().await {
                    Ok(ServerEvent::FrameProcessed(r)) => {
                        if let Some(ms) = r.capture_to_command_ms {
                            lat.lock().unwrap_or_else(|e| e.into_inner()).push(ms);
                        }
                        *lr.lock().unwrap_or_else(|e| e.into_inner()) = Some(r.reason);
                    }
                    Ok(_) => {}
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                    Err(_) => return,
                }
            }
        });
        let mut agent_cfg = AgentConfig::new(SIM_ROVER, server.local_addr(), paired.rover.clone());
        if opts.lockstep {
            // One fixed level: degrading (decimation, lossy codec) would change
            // the frames with host load and break reproducibility.
            agent_cfg.session.degrade.levels.truncate(1);
            agent_cfg.session.degrade.levels[0].max_fps = 1000.0;
        }
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let agent = tokio::spawn(run_agent(
            agent_cfg,
            Box::new(camera),
            drive,
            async move {
                let _ = stop_rx.await;
            },
        ));
        let t0 = Instant::now();
        let mut last_draw = Instant::now() - Duration::from_secs(1);
        let end = loop {
            tokio::time::sleep(Duration::from_millis(20)).await;
            // Held by the operator (the dashboard's STOP) is not stuck: the run goes on.
            if server.live().operator_stop(SIM_ROVER) {
                handle.lock().restart_still_timer();
            }
            let st = *handle.lock().stats();
            let end = if let Some(e) = st.end {
                Some(match e {
                    EndReason::Goal => "goal",
                    EndReason::Fell => "fell",
                    EndReason::Stopped => "stopped",
                    EndReason::Duration => "duration",
                    EndReason::Finished => "finished",
                })
            } else if agent.is_finished() {
                Some("agent-ended")
            } else if t0.elapsed().as_secs_f64() > opts.wall_limit_s {
                Some("wall-limit")
            } else {
                None
            };
            if let Some(v) = view.as_mut() {
                if last_draw.elapsed() >= Duration::from_millis(100) || end.is_some() {
                    last_draw = Instant::now();
                    let lat = latency_of(&latencies);
                    let frames = latencies.lock().unwrap_or_else(|e| e.into_inner()).len() as u64;
                    let sim = handle.lock();
                    let sv = station_view.lock().unwrap_or_else(|e| e.into_inner());
                    v(&Snapshot {
                        world: sim.world(),
                        pose: sim.world_pose(),
                        trail: sim.trail(),
                        prims: sim.prims(),
                        stats: *sim.stats(),
                        applied: sim.applied(),
                        plan: sv.plan.as_ref(),
                        detected: &sv.detected,
                        frames,
                        fps: frames as f64 / t0.elapsed().as_secs_f64().max(1e-3),
                        latency: lat,
                        dashboard: dashboard_addr,
                    });
                }
            }
            if let Some(e) = end {
                break e;
            }
        };
        let wall_s = t0.elapsed().as_secs_f64();
        handle.finish();
        let _ = stop_tx.send(());
        let agent_result = tokio::time::timeout(Duration::from_secs(10), agent).await;
        let frames = server.stats().frames_processed.load(std::sync::atomic::Ordering::Relaxed);
        server.shutdown().await;
        if let Some(d) = dashboard {
            d.shutdown().await;
        }
        if let Some(b) = foxglove {
            let _ = b.shutdown().await;
        }
        collector.abort();
        match agent_result {
            Ok(Ok(Err(e))) => return Err(DemoError::Agent(e)),
            Ok(Err(e)) => return Err(setup("rover agent task", e)),
            _ => {}
        }
        let st = *handle.lock().stats();
        let pose = handle.lock().world_pose();
        let reason = *last_reason.lock().unwrap_or_else(|e| e.into_inner());
        Ok(DemoReport {
            world: opts.world.name.clone(),
            frames,
            fps: frames as f64 / wall_s.max(1e-6),
            latency_ms: latency_of(&latencies),
            collisions: st.collisions,
            fell: st.fell,
            reached_goal: st.reached_goal,
            time_to_goal_s: st.time_to_goal_s,
            min_clearance_m: st.min_clearance_m,
            sim_time_s: st.sim_time_s,
            wall_s,
            distance_m: st.distance_m,
            final_pose: [pose.x_m, pose.y_m, pose.yaw_rad],
            end: end.to_string(),
            lockstep_holds: st.lockstep_holds,
            last_reason: reason.map(|r| format!("{r:?}")),
        })
    })
}

fn latency_of(l: &Mutex<Vec<f64>>) -> LatencyMs {
    let mut v = l.lock().unwrap_or_else(|e| e.into_inner()).clone();
    v.sort_by(|a, b| a.total_cmp(b));
    LatencyMs { p50: percentile(&v, 0.5), p99: percentile(&v, 0.99) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn odometry_points_map_back_to_the_world() {
        let start = [1.0, 2.0, std::f32::consts::FRAC_PI_2];
        // At the start, 1 m ahead of a rover facing +y is (1, 3).
        let p = odom_to_world(start, Pose2D::default(), [1.0, 0.0]);
        assert!((p[0] - 1.0).abs() < 1e-5 && (p[1] - 3.0).abs() < 1e-5, "{p:?}");
    }
}
