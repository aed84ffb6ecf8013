//! `ground-station demo`: the station and a simulated rover over real QUIC on
//! loopback, in one process.
//!
//! Pairs in a temp dir, serves on 127.0.0.1:0, runs the rover agent's library
//! (`rover_agent::link::run_agent`) with the sim camera and sim drive over the
//! real link, and shows the run live (a top-down map redrawn in place) or,
//! with `--headless --json`, prints one JSON summary. The simulation runs
//! lock-step (see `rover_agent::sim`): the same world and seed give the same
//! outcome on every run and on any machine speed. `--duration` is sim time.

use std::io::{IsTerminal, Write};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use protocol::messages::{Pose2D, SteerReason, Twist};
use rover_agent::drive::sim::SimDrive;
use rover_agent::link::{run_agent, AgentConfig};
use rover_agent::sim::render::NoiseParams;
use rover_agent::sim::world::{Prim, PrimKind, World, BUNDLED};
use rover_agent::sim::{EndReason, Episode, SharedSim, Sim, SimCameraConfig, SimConfig, SimStats, SimTiming};
use rover_agent::source::sim::SimCamera;
use serde::Serialize;

use crate::detect_and_plan::{DetectAndPlan, DetectAndPlanConfig};
use crate::link::pairing::pair;
use crate::link::{ProcessorFactory, Server, ServerConfig, ServerEvent};
use crate::planner::Plan;
use crate::processor::{Decision, FrameContext, FrameProcessor, ProcessError};

/// Arguments of `ground-station demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// World: a bundled name (see --list-worlds) or a TOML file.
    #[arg(long, default_value = "indoor_three")]
    pub world: String,
    /// No live view; print a summary at the end.
    #[arg(long)]
    pub headless: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Give up after this many seconds of sim time.
    #[arg(long, default_value_t = 120.0)]
    pub duration: f64,
    /// Camera mode: 848x480 or 424x240.
    #[arg(long, default_value = "848x480")]
    pub resolution: String,
    #[arg(long, default_value_t = 15.0)]
    pub fps: f32,
    /// Run as fast as the loop allows (the default with --headless) instead of in real time.
    #[arg(long)]
    pub fast: bool,
    /// Free-running sim instead of lock-step: link timing then changes the outcome.
    #[arg(long)]
    pub free_running: bool,
    /// Override the world's noise seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// List the bundled worlds and exit.
    #[arg(long)]
    pub list_worlds: bool,
    /// Perfect depth: no D435 noise, holes or edge artefacts.
    #[arg(long)]
    pub no_noise: bool,
    /// Lock-step: ms the camera waits for the command on its frame before re-sending the instant.
    #[arg(long, default_value_t = 400)]
    pub lockstep_wait_ms: u64,
    /// Print the station's decision for every frame to stderr.
    #[arg(long)]
    pub trace: bool,
    /// Time the virtual camera: render N frames of the world at each D435 mode and print ms/frame.
    #[arg(long, value_name = "N")]
    pub bench_render: Option<u32>,
}

/// Runs `ground-station demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.list_worlds {
        for (name, _) in BUNDLED {
            let w = World::bundled(name)?;
            println!("{name:14} {}{}", w.description, if w.reachable { "" } else { " (goal unreachable)" });
        }
        return Ok(());
    }
    let mut world = resolve_world(&args.world)?;
    if let Some(s) = args.seed {
        world.seed = s;
    }
    let (width, height) = parse_resolution(&args.resolution)?;
    if let Some(n) = args.bench_render {
        return bench_render(&world, n.max(1), args.fps, !args.no_noise);
    }
    let opts = DemoOptions {
        world,
        width,
        height,
        fps: args.fps,
        duration_s: args.duration,
        realtime: !(args.headless || args.fast),
        lockstep: !args.free_running,
        trace: args.trace,
        lockstep_wait_ms: args.lockstep_wait_ms,
        noise: NoiseParams { enabled: !args.no_noise, ..NoiseParams::default() },
        ..DemoOptions::new(World::bundled("indoor_three")?)
    };
    let report = if args.headless {
        run_demo(&opts, None)?
    } else {
        let tty = std::io::stdout().is_terminal();
        let mut view = LiveView::new(tty);
        let r = run_demo(&opts, Some(&mut |s: &Snapshot| view.draw(s)));
        view.finish();
        r?
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

/// A bundled world by name, else a TOML file.
pub fn resolve_world(spec: &str) -> anyhow::Result<World> {
    if BUNDLED.iter().any(|(n, _)| *n == spec) {
        return Ok(World::bundled(spec)?);
    }
    let path = Path::new(spec);
    if path.exists() {
        return Ok(World::load(path)?);
    }
    let names: Vec<_> = BUNDLED.iter().map(|(n, _)| *n).collect();
    anyhow::bail!("--world {spec:?}: neither a bundled world ({}) nor an existing file", names.join(", "))
}

fn parse_resolution(s: &str) -> anyhow::Result<(u32, u32)> {
    match s {
        "848x480" => Ok((848, 480)),
        "424x240" => Ok((424, 240)),
        _ => anyhow::bail!("--resolution {s:?}: the D435 modes simulated are 848x480 and 424x240"),
    }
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
            .map(|o| {
                let c = odom_to_world(self.start, odom, [o.centroid[0], o.centroid[1]]);
                (c, [(o.max[0] - o.min[0]) / 2.0, (o.max[1] - o.min[1]) / 2.0])
            })
            .collect();
        if self.trace {
            if let Some(p) = &r.plan {
                eprintln!(
                    "frame {:4} odom ({:+.2}, {:+.2}, {:+4.0}°) {:?} v {:+.2} w {:+.2} heading {:?} clear {:.2} obstacles {} points {} plane {:?}",
                    frame.sequence,
                    odom.x_m,
                    odom.y_m,
                    odom.yaw_rad.to_degrees(),
                    p.reason,
                    p.twist.linear_mps,
                    p.twist.angular_radps,
                    p.heading_rad.map(|h| (h.to_degrees() * 10.0).round() / 10.0),
                    p.clearance_m,
                    r.obstacles.len(),
                    r.points,
                    r.plane.map(|q| q.map(|v| (v * 1000.0).round() / 1000.0)),
                );
            }
        }
        if let Ok(mut v) = self.view.lock() {
            v.plan = r.plan.clone();
            v.detected = detected;
        }
        Ok(d)
    }
}

/// A rover-frame point seen at odometry pose `odom` in world coordinates (start = [x, y, yaw]).
fn odom_to_world(start: [f32; 3], odom: Pose2D, p: [f32; 2]) -> [f32; 2] {
    let (s, c) = odom.yaw_rad.sin_cos();
    let o = [odom.x_m + c * p[0] - s * p[1], odom.y_m + s * p[0] + c * p[1]];
    let (s0, c0) = start[2].sin_cos();
    [start[0] + c0 * o[0] - s0 * o[1], start[1] + s0 * o[0] + c0 * o[1]]
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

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
        // In sim time a command acts one frame after its frame (see rover_agent::sim).
        c.fixed_latency_s = Some(1.0 / cfg.camera.fps);
    }
    c
}

/// Runs one closed-loop simulation over the real link; `view` is called about 10 times a second.
pub fn run_demo(opts: &DemoOptions, mut view: Option<&mut dyn FnMut(&Snapshot)>) -> anyhow::Result<DemoReport> {
    anyhow::ensure!(opts.duration_s.is_finite() && opts.duration_s > 0.0, "duration must be > 0 s (got {})", opts.duration_s);
    let sim_cfg = SimConfig {
        camera: SimCameraConfig { width: opts.width, height: opts.height, fps: opts.fps, noise: opts.noise, ..Default::default() },
        timing: SimTiming { lockstep: opts.lockstep, realtime: opts.realtime, lockstep_wait_ms: opts.lockstep_wait_ms },
        // The sim decides when the run is over (in sim time), so the outcome is reproducible.
        episode: Episode { end_at_goal: true, max_time_s: Some(opts.duration_s), still_for_s: Some(opts.still_for_s) },
        ..Default::default()
    };
    let sim = Sim::new(opts.world.clone(), sim_cfg).with_context(|| format!("world {}", opts.world.name))?;
    let station_cfg = station_config(&sim);
    // Validate once here, so the factory below cannot fail.
    DetectAndPlan::new(station_cfg).context("station processor config")?;
    let handle = SharedSim::new(sim);
    let (camera, drive) = (SimCamera::new(handle.clone()), SimDrive::new(handle.clone()));
    let dir = tempfile::tempdir().context("temp dir for pairing")?;
    let paired = pair(dir.path(), "station", "sim-rover").context("pairing")?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("tokio runtime")?;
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
        let server = Server::start(server_cfg, factory).await.context("starting the station")?;
        let mut events = server.subscribe();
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
        let mut agent_cfg = AgentConfig::new("sim-rover", server.local_addr(), paired.rover.clone());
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
            Box::new(drive),
            async move {
                let _ = stop_rx.await;
            },
        ));
        let t0 = Instant::now();
        let mut last_draw = Instant::now() - Duration::from_secs(1);
        let end = loop {
            tokio::time::sleep(Duration::from_millis(20)).await;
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
        collector.abort();
        match agent_result {
            Ok(Ok(Err(e))) => return Err(anyhow::anyhow!(e).context("rover agent")),
            Ok(Err(e)) => return Err(anyhow::anyhow!(e).context("rover agent task")),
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

fn print_report(r: &DemoReport) {
    println!("world {}: {} after {:.1} s sim ({:.1} s wall)", r.world, r.end, r.sim_time_s, r.wall_s);
    println!(
        "  reached goal: {}{}  collisions: {}  fell: {}  min clearance: {:.3} m  distance: {:.2} m",
        r.reached_goal,
        r.time_to_goal_s.map(|t| format!(" in {t:.1} s")).unwrap_or_default(),
        r.collisions,
        r.fell,
        r.min_clearance_m,
        r.distance_m
    );
    println!(
        "  frames: {}  fps: {:.1}  latency p50 {:.1} ms  p99 {:.1} ms  lock-step holds: {}",
        r.frames, r.fps, r.latency_ms.p50, r.latency_ms.p99, r.lockstep_holds
    );
}

/// Renders `n` frames of `world` from the start pose at 848×480 and 424×240 and prints the median ms/frame.
fn bench_render(world: &World, n: u32, fps: f32, noise: bool) -> anyhow::Result<()> {
    for (w, h) in [(848u32, 480u32), (424, 240)] {
        let cfg = SimConfig {
            camera: SimCameraConfig {
                width: w,
                height: h,
                fps,
                noise: NoiseParams { enabled: noise, ..NoiseParams::default() },
                ..Default::default()
            },
            timing: SimTiming { lockstep: false, ..Default::default() },
            ..Default::default()
        };
        let mut sim = Sim::new(world.clone(), cfg)?;
        let (mut d, mut l) = (Vec::new(), Vec::new());
        let mut times = Vec::with_capacity(n as usize);
        let cpu0 = thread_cpu_ns();
        for _ in 0..n {
            // Move a little each frame so every frame is a new view (and new noise).
            sim.advance(1.0 / fps as f64, Twist { linear_mps: 0.3, angular_radps: 0.2 });
            let t = Instant::now();
            sim.render(&mut d, &mut l);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        // CPU time of this thread, so other processes on a busy host do not count.
        let cpu_ms = match (cpu0, thread_cpu_ns()) {
            (Some(a), Some(b)) => format!(", {:.2} ms CPU/frame", (b - a) as f64 / 1e6 / n as f64),
            _ => String::new(),
        };
        times.sort_by(|a, b| a.total_cmp(b));
        println!(
            "render {}x{} world {}{}: median {:.2} ms/frame, p90 {:.2} ms{cpu_ms} over {} frames ({:.0} fps on one core)",
            w,
            h,
            world.name,
            if noise { "" } else { " (no noise)" },
            percentile(&times, 0.5),
            percentile(&times, 0.9),
            n,
            1e3 / percentile(&times, 0.5)
        );
    }
    Ok(())
}

/// CPU time this thread has run (ns), from Linux's schedstat; None elsewhere.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// The live terminal view: a top-down map redrawn in place, or plain lines when stdout is not a terminal.
struct LiveView {
    tty: bool,
    last_line: Instant,
    started: bool,
}

impl LiveView {
    fn new(tty: bool) -> Self {
        LiveView { tty, last_line: Instant::now() - Duration::from_secs(10), started: false }
    }

    fn draw(&mut self, s: &Snapshot) {
        let status = status_line(s);
        if !self.tty {
            if self.last_line.elapsed() >= Duration::from_secs(1) {
                self.last_line = Instant::now();
                println!("{status}");
            }
            return;
        }
        let (cols, rows) = crossterm::terminal::size().unwrap_or((100, 32));
        let map = draw_map(s, (cols as usize).clamp(20, 160), (rows as usize).saturating_sub(5).clamp(8, 60));
        let mut out = std::io::stdout().lock();
        if !self.started {
            let _ = crossterm::execute!(out, crossterm::terminal::Clear(crossterm::terminal::ClearType::All), crossterm::cursor::Hide);
            self.started = true;
        }
        let _ = crossterm::execute!(out, crossterm::cursor::MoveTo(0, 0));
        let _ = writeln!(out, "ground-station demo — {} — {}\x1b[K", s.world.name, s.world.description);
        for line in map {
            let _ = writeln!(out, "{line}\x1b[K");
        }
        let _ = writeln!(out, "{status}\x1b[K");
        let _ = writeln!(out, "@ rover  # obstacle  ~ drop-off  * detected  . path  G goal\x1b[K");
        let _ = out.flush();
    }

    fn finish(&mut self) {
        if self.tty && self.started {
            let _ = crossterm::execute!(std::io::stdout(), crossterm::cursor::Show);
        }
    }
}

fn status_line(s: &Snapshot) -> String {
    let plan = s.plan.map(|p| format!("{:?}", p.reason)).unwrap_or_else(|| "-".into());
    let ms = |v: f64| if v.is_finite() { format!("{v:5.1}") } else { "    -".into() };
    format!(
        "t {:5.1} s  fps {:4.1}  latency p50 {} ms p99 {} ms  cmd v {:+.2} m/s w {:+.2} rad/s ({plan})  collisions {}  min clearance {:.2} m{}",
        s.stats.sim_time_s,
        s.fps,
        ms(s.latency.p50),
        ms(s.latency.p99),
        s.applied.linear_mps,
        s.applied.angular_radps,
        s.stats.collisions,
        if s.stats.min_clearance_m.is_finite() { s.stats.min_clearance_m } else { 0.0 },
        if s.stats.reached_goal { "  GOAL" } else { "" }
    )
}

fn inside(p: &Prim, x: f32, y: f32) -> bool {
    let (dx, dy) = (x - p.cx, y - p.cy);
    match p.kind {
        PrimKind::Box { hx, hy } => {
            let (s, c) = p.yaw.sin_cos();
            (c * dx + s * dy).abs() <= hx && (-s * dx + c * dy).abs() <= hy
        }
        PrimKind::Cylinder { r } => dx * dx + dy * dy <= r * r,
    }
}

/// The top-down map: world x to the right, y up; a character is twice as tall as wide.
fn draw_map(s: &Snapshot, cols: usize, rows: usize) -> Vec<String> {
    let w = s.world;
    let mut lo = [w.start.x.min(w.goal.x), w.start.y.min(w.goal.y)];
    let mut hi = [w.start.x.max(w.goal.x), w.start.y.max(w.goal.y)];
    for p in s.prims {
        let r = p.bounding_radius_xy();
        // Long walls would stretch the map: only their part near the course counts.
        lo = [lo[0].min(p.cx - r).max(w.start.x.min(w.goal.x) - 3.0), lo[1].min(p.cy - r).max(w.start.y.min(w.goal.y) - 3.0)];
        hi = [hi[0].max(p.cx + r).min(w.start.x.max(w.goal.x) + 3.0), hi[1].max(p.cy + r).min(w.start.y.max(w.goal.y) + 3.0)];
    }
    lo = [lo[0] - 0.5, lo[1] - 0.5];
    hi = [hi[0] + 0.5, hi[1] + 0.5];
    let cell = ((hi[0] - lo[0]) / cols as f32).max((hi[1] - lo[1]) / (2.0 * rows as f32)).max(0.02);
    let to_cell = |x: f32, y: f32| -> Option<(usize, usize)> {
        let c = ((x - lo[0]) / cell).floor();
        let r = ((hi[1] - y) / (2.0 * cell)).floor();
        (c >= 0.0 && r >= 0.0 && (c as usize) < cols && (r as usize) < rows).then_some((r as usize, c as usize))
    };
    let mut grid = vec![vec![' '; cols]; rows];
    for (r, row) in grid.iter_mut().enumerate() {
        for (c, ch) in row.iter_mut().enumerate() {
            let x = lo[0] + (c as f32 + 0.5) * cell;
            let y = hi[1] - (r as f32 + 0.5) * 2.0 * cell;
            if w.hole_at(x, y).is_some() {
                *ch = '~';
            }
            if s.prims.iter().any(|p| inside(p, x, y)) {
                *ch = '#';
            }
        }
    }
    for p in s.trail {
        if let Some((r, c)) = to_cell(p[0], p[1]) {
            if grid[r][c] == ' ' {
                grid[r][c] = '.';
            }
        }
    }
    for (c, _) in s.detected {
        if let Some((r, cc)) = to_cell(c[0], c[1]) {
            grid[r][cc] = '*';
        }
    }
    if let Some((r, c)) = to_cell(w.goal.x, w.goal.y) {
        grid[r][c] = 'G';
    }
    if let Some((r, c)) = to_cell(s.pose.x_m, s.pose.y_m) {
        grid[r][c] = '@';
        // The heading, one cell ahead.
        let arrows = ['→', '↗', '↑', '↖', '←', '↙', '↓', '↘'];
        let k = ((s.pose.yaw_rad.rem_euclid(std::f32::consts::TAU) / std::f32::consts::FRAC_PI_4).round() as usize) % 8;
        let (dx, dy) = s.pose.yaw_rad.sin_cos();
        if let Some((r2, c2)) = to_cell(s.pose.x_m + dy * cell * 1.5, s.pose.y_m + dx * cell * 3.0) {
            if (r2, c2) != (r, c) {
                grid[r2][c2] = arrows[k];
            }
        }
    }
    grid.into_iter().map(|r| r.into_iter().collect()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worlds_resolve_by_name_or_file_and_errors_name_the_input() {
        assert_eq!(resolve_world("narrow_gap").unwrap().name, "narrow_gap");
        let e = resolve_world("no_such_world").unwrap_err().to_string();
        assert!(e.contains("no_such_world") && e.contains("indoor_three"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.toml");
        std::fs::write(&p, "name='mine'\n[start]\nx=0\ny=0\n[goal]\nx=2\ny=0\n").unwrap();
        assert_eq!(resolve_world(p.to_str().unwrap()).unwrap().name, "mine");
        assert!(parse_resolution("640x480").is_err());
    }

    #[test]
    fn odometry_points_map_back_to_the_world() {
        let start = [1.0, 2.0, std::f32::consts::FRAC_PI_2];
        // At the start, 1 m ahead of a rover facing +y is (1, 3).
        let p = odom_to_world(start, Pose2D::default(), [1.0, 0.0]);
        assert!((p[0] - 1.0).abs() < 1e-5 && (p[1] - 3.0).abs() < 1e-5, "{p:?}");
    }
}
