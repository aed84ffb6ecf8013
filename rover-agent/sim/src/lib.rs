//! Closed-loop simulator: worlds, a virtual D435 and rover kinematics.
//!
//! Its own crate, depending only on `protocol`: the rover's binary does not
//! carry it (the agent's sim camera and sim drive are thin adapters behind its
//! `sim` feature), and the demo and the tests use it directly.
//!
//! [`Sim`] holds one world, the rover's state and the virtual camera. The sim
//! camera (`rover_agent::source::sim::SimCamera`) and the sim drive
//! (`rover_agent::drive::sim::SimDrive`) share it through a [`SimHandle`]
//! (`Arc` of a mutex and a condvar).
//!
//! # Sim time and determinism
//!
//! Sim time only advances when the camera takes a frame: each frame steps the
//! physics by exactly `1 / fps` (in `physics_dt_s` sub-steps), so sim time never
//! depends on how fast the host runs. Two ways to choose the twist for a step:
//!
//! - **Lock-step** (`SimTiming::lockstep`): before stepping past frame N the
//!   camera waits until the drive has applied the station's command answering
//!   frame N (it came over the link; the drive sees its frame sequence), and
//!   the step uses that command's twist. If none arrives within
//!   `lockstep_wait_ms` (no clock offset yet, a dropped frame...), the camera
//!   does not advance the sim: it renders the same instant again. Noise is seeded by `(seed, step)`, so a
//!   re-rendered step is the same frame, and the outcome only depends on the
//!   seed — not on link timing or host speed.
//!   In sim time a command thus takes effect one frame period after its
//!   frame; the station should plan with that latency (`fixed_latency_s`).
//! - **Free-running** (lock-step off): each step uses whatever twist the drive
//!   applied last, so the link's real delays show up in sim time and outcomes
//!   depend on timing. Use it with `realtime` to watch the loop as it is.
//!
//! `SimTiming::realtime` additionally paces frames to the wall clock at `fps`
//! (a live demo looks natural); with lock-step on it only ever slows the loop
//! down, so it does not change the outcome.

pub mod collision;
pub mod kinematics;
pub mod render;
pub mod world;

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use protocol::camera::{Extrinsics, Intrinsics};
use protocol::config::ConfigError;
use protocol::messages::{Pose2D, Twist};
use serde::{Deserialize, Serialize};

use collision::{hole_distance, prim_distance, Rect};
use kinematics::{wrap_angle, DiffDrive, RoverSpec};
use render::{NoiseParams, RenderTargets, Renderer, RoverPose};
use world::{Prim, PrimKind, World};

/// Errors from loading worlds or configuring the simulator.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum SimError {
    #[error("world {origin}: {detail}")]
    World { origin: String, detail: String },
    #[error("sim config: {0}")]
    Config(ConfigError),
}

/// The virtual camera's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimCameraConfig {
    /// 848×480 or 424×240 are the D435's modes used here; any size works.
    pub width: u32,
    pub height: u32,
    pub fps: f32,
    pub extrinsics: Extrinsics,
    pub noise: NoiseParams,
}

impl Default for SimCameraConfig {
    fn default() -> Self {
        SimCameraConfig { width: 848, height: 480, fps: 15.0, extrinsics: Extrinsics::default(), noise: NoiseParams::default() }
    }
}

impl SimCameraConfig {
    /// A D435 at 87°×58° with this config's size (the D435 keeps its FOV when scaled).
    pub fn intrinsics(&self) -> Intrinsics {
        if (self.width, self.height) == (848, 480) {
            Intrinsics::d435_848x480()
        } else {
            Intrinsics::from_fov(self.width, self.height, 87f32.to_radians(), 58f32.to_radians())
        }
    }
}

/// How sim time relates to the link and the wall clock (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimTiming {
    pub lockstep: bool,
    pub realtime: bool,
    /// Lock-step: how long to wait for the decision on the last frame (ms).
    pub lockstep_wait_ms: u64,
}

impl Default for SimTiming {
    fn default() -> Self {
        SimTiming { lockstep: true, realtime: false, lockstep_wait_ms: 400 }
    }
}

/// Everything a simulation needs besides the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub rover: RoverSpec,
    pub camera: SimCameraConfig,
    pub timing: SimTiming,
    /// Physics sub-step (s).
    pub physics_dt_s: f32,
    pub episode: Episode,
}

/// When a run ends, decided inside the simulation (in sim time), so the
/// outcome does not depend on how quickly someone notices.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Episode {
    /// End when the rover reaches the goal.
    pub end_at_goal: bool,
    /// End after this much sim time (s).
    pub max_time_s: Option<f64>,
    /// End when the rover has not moved for this long (s): stopped for good.
    pub still_for_s: Option<f64>,
}

impl Default for Episode {
    fn default() -> Self {
        Episode { end_at_goal: true, max_time_s: None, still_for_s: None }
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EndReason {
    Goal,
    Fell,
    /// The rover stood still for `still_for_s`.
    Stopped,
    /// `max_time_s` passed.
    Duration,
    /// Someone called [`Sim::finish`].
    Finished,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            rover: RoverSpec::default(),
            camera: SimCameraConfig::default(),
            timing: SimTiming::default(),
            physics_dt_s: 0.005,
            episode: Episode::default(),
        }
    }
}

impl SimConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        self.check().map_err(SimError::Config)
    }

    /// Every value; keys are relative to the `[sim]` table.
    fn check(&self) -> Result<(), ConfigError> {
        self.rover.validate().map_err(|e| e.within("rover"))?;
        self.camera.noise.validate().map_err(|e| e.within("camera.noise"))?;
        self.camera.intrinsics().validate().map_err(|e| ConfigError::new("camera", e.to_string()))?;
        self.camera.extrinsics.validate().map_err(|e| ConfigError::new("camera.extrinsics", e.to_string()))?;
        if !(self.camera.fps.is_finite() && self.camera.fps > 0.0 && self.camera.fps <= 120.0) {
            return Err(ConfigError::new("camera.fps", format!("must be in (0, 120] (got {})", self.camera.fps)));
        }
        let dt = self.physics_dt_s;
        if !(dt.is_finite() && dt > 0.0 && dt <= 0.1) {
            return Err(ConfigError::new("physics_dt_s", format!("must be in (0, 0.1] (got {dt})")));
        }
        for (v, what) in [(self.episode.max_time_s, "episode.max_time_s"), (self.episode.still_for_s, "episode.still_for_s")] {
            if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
                return Err(ConfigError::new(what, format!("must be > 0 s (got {v})")));
            }
        }
        if self.timing.lockstep {
            protocol::config::in_range("timing.lockstep_wait_ms", self.timing.lockstep_wait_ms, 1, 60_000)?;
        }
        Ok(())
    }
}

/// What happened so far in a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimStats {
    pub sim_time_s: f64,
    /// Physics steps taken through frames (not counting re-rendered ones).
    pub steps: u64,
    pub frames: u64,
    /// Frames where lock-step gave up waiting and held sim time.
    pub lockstep_holds: u64,
    /// Contacts of the footprint with an obstacle or a drop-off edge (each onset counts once).
    pub collisions: u32,
    /// The rover's centre went over a hole.
    pub fell: bool,
    pub reached_goal: bool,
    pub time_to_goal_s: Option<f64>,
    /// Smallest footprint-to-obstacle (or drop-off edge) distance seen (m).
    pub min_clearance_m: f32,
    pub distance_m: f64,
    /// Sim time the rover last moved (m/s or rad/s above a small threshold).
    pub last_moving_s: f64,
    /// Set when the run has ended.
    pub end: Option<EndReason>,
}

/// One simulation: world, rover, camera.
pub struct Sim {
    world: World,
    cfg: SimConfig,
    drive: DiffDrive,
    /// Twist the drive backend applied last.
    applied: Twist,
    /// The newest command applied that answers a frame: (frame sequence, twist).
    answered: Option<(u64, Twist)>,
    renderer: Renderer,
    prims: Vec<Prim>,
    stats: SimStats,
    in_contact: bool,
    /// Set to end the run: the camera then reports the end of its stream.
    finished: bool,
    /// Trail of world positions, one per step, for displays.
    trail: Vec<[f32; 2]>,
}

impl Sim {
    pub fn new(world: World, cfg: SimConfig) -> Result<Sim, SimError> {
        cfg.validate()?;
        world.validate().map_err(|detail| SimError::World { origin: world.name.clone(), detail })?;
        let intr = cfg.camera.intrinsics();
        let renderer = Renderer::new(intr, cfg.camera.extrinsics, cfg.camera.noise, world.seed);
        let drive = DiffDrive {
            x: world.start.x as f64,
            y: world.start.y as f64,
            yaw: (world.start.yaw_deg as f64).to_radians(),
            v: 0.0,
            w: 0.0,
        };
        let mut sim = Sim {
            drive,
            cfg,
            applied: Twist::STOP,
            answered: None,
            renderer,
            prims: Vec::new(),
            stats: SimStats {
                sim_time_s: 0.0,
                steps: 0,
                frames: 0,
                lockstep_holds: 0,
                collisions: 0,
                fell: false,
                reached_goal: false,
                time_to_goal_s: None,
                min_clearance_m: f32::INFINITY,
                distance_m: 0.0,
                last_moving_s: 0.0,
                end: None,
            },
            in_contact: false,
            finished: false,
            trail: Vec::new(),
            world,
        };
        sim.world.prims_at(0.0, &mut sim.prims);
        sim.check_contacts(false);
        sim.trail.push([sim.drive.x as f32, sim.drive.y as f32]);
        Ok(sim)
    }

    pub fn world(&self) -> &World {
        &self.world
    }
    /// Restarts the `episode.still_for_s` timer: the rover stands still on
    /// purpose (an operator's stop), which must not end the run as stuck.
    pub fn restart_still_timer(&mut self) {
        self.stats.last_moving_s = self.stats.sim_time_s;
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    pub fn stats(&self) -> &SimStats {
        &self.stats
    }
    pub fn intrinsics(&self) -> Intrinsics {
        *self.renderer.intrinsics()
    }
    /// Obstacles as they stand now.
    pub fn prims(&self) -> &[Prim] {
        &self.prims
    }
    /// World positions of the rover so far.
    pub fn trail(&self) -> &[[f32; 2]] {
        &self.trail
    }
    pub fn applied(&self) -> Twist {
        self.applied
    }
    /// Current forward speed and turn rate of the rover (m/s, rad/s).
    pub fn velocity(&self) -> (f32, f32) {
        (self.drive.v as f32, self.drive.w as f32)
    }
    pub fn is_finished(&self) -> bool {
        self.finished
    }
    /// Ends the run: the sim camera returns the end of its stream next.
    pub fn finish(&mut self) {
        self.end(EndReason::Finished);
    }

    fn end(&mut self, why: EndReason) {
        self.finished = true;
        self.stats.end.get_or_insert(why);
    }

    /// The rover's pose in the world frame.
    pub fn world_pose(&self) -> Pose2D {
        Pose2D { x_m: self.drive.x as f32, y_m: self.drive.y as f32, yaw_rad: self.drive.yaw as f32 }
    }

    /// The rover's pose in its odometry frame (the start pose is the origin).
    pub fn odometry(&self) -> Pose2D {
        let s = self.world.start;
        let yaw0 = (s.yaw_deg as f64).to_radians();
        let (dx, dy) = (self.drive.x - s.x as f64, self.drive.y - s.y as f64);
        let (sn, cs) = yaw0.sin_cos();
        Pose2D {
            x_m: (cs * dx + sn * dy) as f32,
            y_m: (-sn * dx + cs * dy) as f32,
            yaw_rad: wrap_angle(self.drive.yaw - yaw0) as f32,
        }
    }

    /// The world's goal in the rover's odometry frame (what the station's planner is given).
    pub fn goal_in_odometry(&self) -> [f32; 2] {
        let s = self.world.start;
        let yaw0 = s.yaw_deg.to_radians();
        let (dx, dy) = (self.world.goal.x - s.x, self.world.goal.y - s.y);
        let (sn, cs) = yaw0.sin_cos();
        [cs * dx + sn * dy, -sn * dx + cs * dy]
    }

    /// The rover's footprint rectangle now.
    pub fn footprint(&self) -> Rect {
        let r = &self.cfg.rover;
        Rect { cx: self.drive.x as f32, cy: self.drive.y as f32, yaw: self.drive.yaw as f32, hx: r.length_m / 2.0, hy: r.width_m / 2.0 }
    }

    /// The drive backend applied a twist; `frame_sequence` names the frame
    /// whose command it is (None: the rover's own stop).
    pub fn set_applied(&mut self, twist: Twist, frame_sequence: Option<u64>) {
        self.applied = twist;
        if let Some(f) = frame_sequence {
            if self.answered.is_none_or(|(a, _)| f >= a) {
                self.answered = Some((f, twist));
            }
        }
    }

    /// Advances sim time by `dt` seconds with `twist` commanded.
    pub fn advance(&mut self, dt: f64, twist: Twist) {
        let h = self.cfg.physics_dt_s as f64;
        let n = (dt / h).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        for _ in 0..n {
            if self.finished {
                break;
            }
            self.substep(h, twist);
        }
        self.stats.steps += 1;
        self.trail.push([self.drive.x as f32, self.drive.y as f32]);
    }

    fn substep(&mut self, h: f64, twist: Twist) {
        self.stats.sim_time_s += h;
        let t = self.stats.sim_time_s;
        self.world.prims_at(t as f32, &mut self.prims);
        if self.stats.fell {
            return; // a rover that fell stays where it fell
        }
        let before = self.drive;
        self.drive.step(&self.cfg.rover, twist.linear_mps, twist.angular_radps, h);
        let blocked = self.blocked_by_solid() || self.too_steep();
        if blocked {
            // The body cannot pass through solid obstacles: stay put, wheels stalled.
            self.drive = DiffDrive { v: 0.0, w: 0.0, ..before };
        }
        self.stats.distance_m += ((self.drive.x - before.x).powi(2) + (self.drive.y - before.y).powi(2)).sqrt();
        if self.drive.v.abs() > 0.01 || self.drive.w.abs() > 0.02 {
            self.stats.last_moving_s = t;
        }
        self.check_contacts(blocked);
        let g = self.world.goal;
        let dg = ((self.drive.x - g.x as f64).powi(2) + (self.drive.y - g.y as f64).powi(2)).sqrt();
        if !self.stats.reached_goal && dg < g.radius as f64 {
            self.stats.reached_goal = true;
            self.stats.time_to_goal_s = Some(t);
        }
        let ep = self.cfg.episode;
        if self.stats.reached_goal && ep.end_at_goal {
            self.end(EndReason::Goal);
        } else if self.stats.fell {
            self.end(EndReason::Fell);
        } else if ep.still_for_s.is_some_and(|s| t > s && t - self.stats.last_moving_s > s) {
            self.end(EndReason::Stopped);
        } else if ep.max_time_s.is_some_and(|m| t >= m) {
            self.end(EndReason::Duration);
        }
    }

    /// Steps taller than the rover can climb, as solid boxes.
    fn tall_steps(&self) -> impl Iterator<Item = Prim> + '_ {
        let max = self.cfg.rover.max_step_m;
        self.world.ground.steps.iter().filter(move |s| s.height > max).map(|s| Prim {
            kind: PrimKind::Box { hx: (s.max[0] - s.min[0]) / 2.0, hy: (s.max[1] - s.min[1]) / 2.0 },
            cx: (s.min[0] + s.max[0]) / 2.0,
            cy: (s.min[1] + s.max[1]) / 2.0,
            yaw: 0.0,
            z0: 0.0,
            height: s.height,
        })
    }

    /// The body's height, pitch and roll where it stands, from the ground
    /// under the middles of its four sides (a side over a hole rests at the
    /// height of the centre).
    pub fn attitude(&self) -> RoverPose {
        let (x, y, yaw) = (self.drive.x as f32, self.drive.y as f32, self.drive.yaw as f32);
        let r = &self.cfg.rover;
        let centre = self.world.support_height(x, y).unwrap_or(0.0);
        let (s, c) = yaw.sin_cos();
        let at = |f: f32, l: f32| self.world.support_height(x + c * f - s * l, y + s * f + c * l).unwrap_or(centre);
        let (hf, hb) = (at(r.length_m / 2.0, 0.0), at(-r.length_m / 2.0, 0.0));
        let (hl, hr) = (at(0.0, r.width_m / 2.0), at(0.0, -r.width_m / 2.0));
        RoverPose {
            x,
            y,
            yaw,
            z: (hf + hb + hl + hr) / 4.0,
            pitch: -((hf - hb) / r.length_m).atan(),
            roll: ((hl - hr) / r.width_m).atan(),
        }
    }

    /// Ground steeper than the rover climbs (pitch or roll): its wheels slip back.
    fn too_steep(&self) -> bool {
        let a = self.attitude();
        let max = self.cfg.rover.max_slope_deg.to_radians();
        a.pitch.abs() > max || a.roll.abs() > max
    }

    fn blocked_by_solid(&self) -> bool {
        let fp = self.footprint();
        self.prims.iter().chain(self.tall_steps().collect::<Vec<_>>().iter()).any(|p| prim_distance(&fp, p) <= 0.0)
    }

    /// Updates clearance, collisions and falls for the current pose;
    /// `blocked`: the last motion was stopped by a solid obstacle.
    fn check_contacts(&mut self, blocked: bool) {
        let fp = self.footprint();
        let mut clear = f32::INFINITY;
        for p in self.prims.iter().copied().chain(self.tall_steps().collect::<Vec<_>>()) {
            clear = clear.min(prim_distance(&fp, &p));
        }
        for hole in &self.world.ground.holes {
            clear = clear.min(hole_distance(&fp, hole));
        }
        if blocked {
            clear = 0.0;
        }
        self.stats.min_clearance_m = self.stats.min_clearance_m.min(clear);
        // A contact lasts until the rover is 1 cm clear again, so pushing against a wall is one collision.
        if clear < 1e-3 && !self.in_contact {
            self.stats.collisions += 1;
            self.in_contact = true;
        } else if clear > 0.01 {
            self.in_contact = false;
        }
        if self.world.hole_at(self.drive.x as f32, self.drive.y as f32).is_some() {
            self.stats.fell = true;
            self.drive.v = 0.0;
            self.drive.w = 0.0;
        }
    }

    /// Renders the camera's view now into `depth` (mm) and `labels`.
    pub fn render(&mut self, depth: &mut Vec<u16>, labels: &mut Vec<u16>) {
        let pose = self.attitude();
        let step = self.stats.steps;
        self.renderer.render(&self.world, &self.prims, pose, step, 0.001, RenderTargets { depth, labels });
        self.stats.frames += 1;
    }

}

/// A [`Sim`] shared by the sim camera, the sim drive and whoever watches the run.
pub struct SharedSim {
    sim: Mutex<Sim>,
    changed: Condvar,
}

/// Shared handle to one simulation.
pub type SimHandle = Arc<SharedSim>;

impl SharedSim {
    pub fn new(sim: Sim) -> SimHandle {
        Arc::new(SharedSim { sim: Mutex::new(sim), changed: Condvar::new() })
    }

    /// Locks the simulation (a panicked holder does not poison it for the others).
    pub fn lock(&self) -> MutexGuard<'_, Sim> {
        self.sim.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The drive backend applied `twist`, answering `frame_sequence` if it is a station command.
    pub fn apply(&self, twist: Twist, frame_sequence: Option<u64>) {
        self.lock().set_applied(twist, frame_sequence);
        self.changed.notify_all();
    }

    /// Ends the run and wakes a waiting camera.
    pub fn finish(&self) {
        self.lock().finish();
        self.changed.notify_all();
    }

    /// Steps sim time past the current instant (see the module docs) and
    /// returns whether it advanced (false: lock-step held the instant).
    /// `instant_first` is the sequence of the first frame rendered at the
    /// current instant: a command answering it or any re-render of it (they
    /// are the same frame) lets the sim step.
    pub fn step_after_frame(&self, instant_first: Option<u64>) -> bool {
        let mut sim = self.lock();
        let dt = 1.0 / sim.cfg.camera.fps as f64;
        let Some(last) = instant_first else { return false };
        if !sim.cfg.timing.lockstep {
            let tw = sim.applied;
            sim.advance(dt, tw);
            return true;
        }
        let deadline = Instant::now() + Duration::from_millis(sim.cfg.timing.lockstep_wait_ms);
        loop {
            if sim.finished {
                return false;
            }
            if let Some((f, tw)) = sim.answered {
                if f >= last {
                    sim.advance(dt, tw);
                    return true;
                }
            }
            let now = Instant::now();
            if now >= deadline {
                sim.stats.lockstep_holds += 1;
                return false;
            }
            sim = self.changed.wait_timeout(sim, deadline - now).unwrap_or_else(|e| e.into_inner()).0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim(world: &str) -> Sim {
        let w = World::bundled(world).unwrap();
        let cfg = SimConfig {
            camera: SimCameraConfig { width: 424, height: 240, ..Default::default() },
            ..Default::default()
        };
        Sim::new(w, cfg).unwrap()
    }

    #[test]
    fn bad_camera_extrinsics_are_a_config_error() {
        let mut cfg = SimConfig::default();
        cfg.camera.extrinsics.pitch_rad = f32::NAN;
        let e = Sim::new(World::bundled("indoor_three").unwrap(), cfg).err().expect("NaN pitch accepted").to_string();
        assert!(e.contains("camera.extrinsics") && e.contains("pitch_rad"), "{e}");
    }

    #[test]
    fn driving_into_a_wall_counts_one_collision_and_stops() {
        let mut s = sim("dead_end");
        for _ in 0..400 {
            s.advance(0.05, Twist { linear_mps: 0.5, angular_radps: 0.0 });
        }
        assert_eq!(s.stats().collisions, 1, "{:?} {:?}", s.stats(), s.world_pose());
        assert_eq!(s.stats().min_clearance_m, 0.0);
        assert!(s.velocity().0.abs() < 1e-6);
    }

    #[test]
    fn driving_off_the_ledge_falls() {
        let mut s = sim("drop_off");
        for _ in 0..600 {
            s.advance(0.05, Twist { linear_mps: 0.5, angular_radps: 0.0 });
        }
        assert!(s.stats().fell && s.stats().collisions >= 1, "{:?}", s.stats());
    }

    #[test]
    fn odometry_starts_at_zero_and_goal_is_relative() {
        let mut s = sim("indoor_three");
        let o = s.odometry();
        assert!(o.x_m.abs() < 1e-6 && o.y_m.abs() < 1e-6 && o.yaw_rad.abs() < 1e-6);
        let g = s.goal_in_odometry();
        let w = s.world().clone();
        let yaw0 = w.start.yaw_deg.to_radians();
        let back = [w.start.x + g[0] * yaw0.cos() - g[1] * yaw0.sin(), w.start.y + g[0] * yaw0.sin() + g[1] * yaw0.cos()];
        assert!((back[0] - w.goal.x).abs() < 1e-4 && (back[1] - w.goal.y).abs() < 1e-4);
        s.advance(1.0, Twist { linear_mps: 0.3, angular_radps: 0.0 });
        assert!(s.odometry().x_m > 0.1, "moving forward increases odometry x");
    }

    #[test]
    fn episode_ends_inside_the_sim() {
        let mut s = sim("narrow_gap");
        s.cfg.episode = Episode { end_at_goal: true, max_time_s: Some(2.0), still_for_s: None };
        for _ in 0..100 {
            s.advance(0.1, Twist { linear_mps: 0.2, angular_radps: 0.0 });
        }
        assert_eq!(s.stats().end, Some(EndReason::Duration));
        assert!((s.stats().sim_time_s - 2.0).abs() < 0.01, "stops stepping at the end: {}", s.stats().sim_time_s);
        let mut s = sim("narrow_gap");
        s.cfg.episode.still_for_s = Some(1.0);
        for _ in 0..30 {
            s.advance(0.1, Twist::STOP);
        }
        assert_eq!(s.stats().end, Some(EndReason::Stopped));
        assert!(s.is_finished());
    }

    #[test]
    fn config_parses_with_defaults_and_rejects_bad_values() {
        let c: SimConfig = toml::from_str("[camera]\nwidth = 424\nheight = 240\n[timing]\nlockstep = false\n").unwrap();
        assert_eq!((c.camera.width, c.camera.fps, c.timing.lockstep, c.physics_dt_s), (424, 15.0, false, 0.005));
        c.validate().unwrap();
        let bad = SimConfig { physics_dt_s: 0.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("physics_dt_s"));
        let mut bad = SimConfig::default();
        bad.camera.fps = -1.0;
        assert!(bad.validate().unwrap_err().to_string().contains("fps"));
        let mut bad = SimConfig::default();
        bad.rover.width_m = 0.0;
        assert!(Sim::new(World::bundled("clutter").unwrap(), bad).is_err());
    }

    #[test]
    fn lockstep_holds_without_a_decision_and_steps_with_one() {
        let w = World::bundled("indoor_three").unwrap();
        let cfg = SimConfig {
            camera: SimCameraConfig { width: 424, height: 240, ..Default::default() },
            timing: SimTiming { lockstep: true, realtime: false, lockstep_wait_ms: 20 },
            ..Default::default()
        };
        let h = SharedSim::new(Sim::new(w, cfg).unwrap());
        assert!(!h.step_after_frame(Some(0)), "no command yet: hold");
        assert_eq!(h.lock().stats().lockstep_holds, 1);
        h.apply(Twist::STOP, None);
        assert!(!h.step_after_frame(Some(0)), "the rover's own stop answers no frame: hold");
        let tw = Twist { linear_mps: 0.2, angular_radps: 0.0 };
        h.apply(tw, Some(0));
        h.apply(Twist::STOP, None); // a watchdog stop afterwards does not change the step's twist
        assert!(h.step_after_frame(Some(0)));
        assert_eq!(h.lock().stats().steps, 1);
        assert!(h.lock().velocity().0 > 0.0);
        assert!(!h.step_after_frame(Some(1)), "frame 1 not answered yet");
        h.apply(tw, Some(2));
        assert!(h.step_after_frame(Some(1)), "frame 2 re-rendered frame 1's instant: its answer counts");
    }
}
