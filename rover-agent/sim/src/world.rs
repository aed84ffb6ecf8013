//! Simulated worlds, as TOML files: ground (flat, holes/drop-offs, steps,
//! ramps and hills), obstacles (boxes, cylinders, walls, thin poles), obstacles
//! moving along looping paths, the rover's start pose and its goal.
//!
//! World frame: x, y on the ground, z up (metres); yaw counter-clockwise.

use serde::{Deserialize, Serialize};

use super::SimError;

/// A whole simulated course.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Seed of the camera noise: the same seed gives the same frames.
    #[serde(default = "default_seed")]
    pub seed: u64,
    pub start: StartPose,
    pub goal: Goal,
    /// Whether the goal can be reached (tests expect a safe stop where it cannot).
    #[serde(default = "yes")]
    pub reachable: bool,
    #[serde(default)]
    pub ground: Ground,
    #[serde(default)]
    pub obstacles: Vec<ObstacleSpec>,
}

fn default_seed() -> u64 {
    1
}
fn yes() -> bool {
    true
}

/// Where the rover starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartPose {
    pub x: f32,
    pub y: f32,
    #[serde(default)]
    pub yaw_deg: f32,
}

/// Where the rover should go (world frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Goal {
    pub x: f32,
    pub y: f32,
    /// Reached when the rover's centre is this close (m).
    #[serde(default = "default_goal_radius")]
    pub radius: f32,
}

fn default_goal_radius() -> f32 {
    0.3
}

/// The ground: a plane at z = 0 modified by holes, steps, ramps and hills.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Ground {
    /// Pits and drop-offs: no ground inside the rectangle down to `depth`.
    pub holes: Vec<Hole>,
    /// Raised flat platforms (a kerb, a door sill).
    pub steps: Vec<Step>,
    /// Linear slopes along x inside a rectangle.
    pub ramps: Vec<Ramp>,
    /// Smooth cosine bumps.
    pub hills: Vec<Hill>,
}

/// An axis-aligned pit: the ground is missing inside `min..max`, its floor `depth` below.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hole {
    pub min: [f32; 2],
    pub max: [f32; 2],
    pub depth: f32,
}

/// An axis-aligned flat platform `height` above the ground.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    pub min: [f32; 2],
    pub max: [f32; 2],
    pub height: f32,
}

/// Ground rising linearly by `rise` from `min[0]` to `max[0]` across `min[1]..max[1]`,
/// staying at `rise` beyond `max[0]` while inside `min[1]..max[1]` up to `plateau_end_x`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ramp {
    pub min: [f32; 2],
    pub max: [f32; 2],
    pub rise: f32,
    #[serde(default)]
    pub plateau_end_x: Option<f32>,
}

/// A cosine bump of `height` and `radius` centred at (x, y).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hill {
    pub x: f32,
    pub y: f32,
    pub radius: f32,
    pub height: f32,
}

/// One obstacle: a shape, optionally moving.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObstacleSpec {
    #[serde(flatten)]
    pub shape: Shape,
    /// Makes the obstacle move: its centre follows the path instead of staying put.
    #[serde(default)]
    pub path: Option<MotionPath>,
}

/// Obstacle shapes; all stand on z = 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Shape {
    /// A box: `size` = [length along its x, width, height].
    Box {
        x: f32,
        y: f32,
        size: [f32; 3],
        #[serde(default)]
        yaw_deg: f32,
    },
    Cylinder { x: f32, y: f32, radius: f32, height: f32 },
    /// A wall from one point to another.
    Wall {
        from: [f32; 2],
        to: [f32; 2],
        #[serde(default = "default_wall_thickness")]
        thickness: f32,
        #[serde(default = "default_wall_height")]
        height: f32,
    },
    /// A thin pole (a cylinder of a few centimetres; hard for stereo depth).
    Pole {
        x: f32,
        y: f32,
        #[serde(default = "default_pole_radius")]
        radius: f32,
        #[serde(default = "default_wall_height")]
        height: f32,
    },
}

fn default_wall_thickness() -> f32 {
    0.1
}
fn default_wall_height() -> f32 {
    0.8
}
fn default_pole_radius() -> f32 {
    0.025
}

/// A path an obstacle's centre follows at constant speed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionPath {
    /// Absolute centre positions (world frame).
    pub waypoints: Vec<[f32; 2]>,
    /// m/s along the path.
    pub speed: f32,
    /// `loop` goes back to the first waypoint; `ping_pong` retraces the path;
    /// `once` stops at the last waypoint.
    #[serde(default)]
    pub mode: PathMode,
    /// Seconds it stands still at each waypoint it reaches (a pedestrian that stops and starts).
    #[serde(default)]
    pub dwell_s: f32,
    /// Seconds it stands at the first waypoint before it sets off.
    #[serde(default)]
    pub start_s: f32,
}

/// How a [`MotionPath`] repeats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PathMode {
    Loop,
    #[default]
    PingPong,
    Once,
}

/// A primitive the renderer and collision checks work with: an upright box
/// or cylinder standing on z = `z0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prim {
    pub kind: PrimKind,
    pub cx: f32,
    pub cy: f32,
    pub yaw: f32,
    pub z0: f32,
    pub height: f32,
}

/// Shape of a [`Prim`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PrimKind {
    /// Half extents along the box's own x and y.
    Box { hx: f32, hy: f32 },
    Cylinder { r: f32 },
}

impl Prim {
    /// Radius of a vertical cylinder around the centre that holds the whole prim.
    pub fn bounding_radius_xy(&self) -> f32 {
        match self.kind {
            PrimKind::Box { hx, hy } => (hx * hx + hy * hy).sqrt(),
            PrimKind::Cylinder { r } => r,
        }
    }
}

impl MotionPath {
    /// The points visited in one period (the first again at the end for
    /// `loop`, the way back for `ping_pong`).
    fn cycle(&self) -> Vec<[f32; 2]> {
        let mut pts = self.waypoints.clone();
        match self.mode {
            PathMode::Loop => pts.push(pts[0]),
            PathMode::PingPong => {
                let back: Vec<_> = pts.iter().rev().skip(1).copied().collect();
                pts.extend(back);
            }
            PathMode::Once => {}
        }
        pts
    }

    /// Centre position at time `t` (s).
    pub fn position(&self, t: f32) -> [f32; 2] {
        let pts = self.cycle();
        let lens: Vec<f32> = pts.windows(2).map(|w| dist(w[0], w[1])).collect();
        let total: f32 = lens.iter().sum();
        if total <= 0.0 || self.speed <= 0.0 {
            return pts[0];
        }
        let dwell = self.dwell_s.max(0.0);
        // One period: each segment's travel time, then its dwell at the waypoint it reaches.
        let period = total / self.speed + dwell * lens.len() as f32;
        let mut s = (t - self.start_s.max(0.0)).max(0.0);
        if self.mode == PathMode::Once {
            s = s.min(period);
        } else {
            s = s.rem_euclid(period);
        }
        for (i, &l) in lens.iter().enumerate() {
            let travel = l / self.speed;
            let (a, b) = (pts[i], pts[i + 1]);
            if s <= travel && l > 0.0 {
                let f = s / travel;
                return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f];
            }
            s -= travel;
            if s <= dwell {
                return b;
            }
            s -= dwell;
        }
        pts[pts.len() - 1]
    }

    /// Centre velocity at time `t` (m/s; zero while dwelling), for ground truth.
    pub fn velocity(&self, t: f32) -> [f32; 2] {
        let h = 1e-3;
        let (a, b) = (self.position(t - h), self.position(t + h));
        [(b[0] - a[0]) / (2.0 * h), (b[1] - a[1]) / (2.0 * h)]
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl Shape {
    /// The shape as a primitive, centred at `center` if given (moving obstacles).
    pub fn prim(&self, center: Option<[f32; 2]>) -> Prim {
        let (kind, c, yaw, height) = match *self {
            Shape::Box { x, y, size, yaw_deg } => {
                (PrimKind::Box { hx: size[0] / 2.0, hy: size[1] / 2.0 }, [x, y], yaw_deg.to_radians(), size[2])
            }
            Shape::Cylinder { x, y, radius, height } | Shape::Pole { x, y, radius, height } => {
                (PrimKind::Cylinder { r: radius }, [x, y], 0.0, height)
            }
            Shape::Wall { from, to, thickness, height } => {
                let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
                let len = (dx * dx + dy * dy).sqrt();
                let mid = [(from[0] + to[0]) / 2.0, (from[1] + to[1]) / 2.0];
                // The wall's ends are capped by its thickness so corners of joined walls close.
                (PrimKind::Box { hx: len / 2.0 + thickness / 2.0, hy: thickness / 2.0 }, mid, dy.atan2(dx), height)
            }
        };
        let c = center.unwrap_or(c);
        Prim { kind, cx: c[0], cy: c[1], yaw, z0: 0.0, height }
    }
}

impl World {
    /// Parses a world from TOML text; `origin` names the input in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<World, SimError> {
        let w: World =
            toml::from_str(text).map_err(|e| SimError::World { origin: origin.to_string(), detail: e.to_string() })?;
        w.validate().map_err(|detail| SimError::World { origin: origin.to_string(), detail })?;
        Ok(w)
    }

    /// Reads a world file.
    pub fn load(path: &std::path::Path) -> Result<World, SimError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| SimError::World { origin: origin.clone(), detail: e.to_string() })?;
        Self::from_toml(&text, &origin)
    }

    /// A bundled world by name (see [`BUNDLED`]).
    pub fn bundled(name: &str) -> Result<World, SimError> {
        let (_, text) = BUNDLED.iter().find(|(n, _)| *n == name).ok_or_else(|| SimError::World {
            origin: name.to_string(),
            detail: format!(
                "no bundled world of that name (bundled: {})",
                BUNDLED.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
            ),
        })?;
        Self::from_toml(text, name)
    }

    /// Checks sizes are positive and numbers finite.
    pub fn validate(&self) -> Result<(), String> {
        let finite = |v: f32, what: &str| if v.is_finite() { Ok(()) } else { Err(format!("{what} is not finite")) };
        let pos = |v: f32, what: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{what} must be > 0 (got {v})"))
            }
        };
        finite(self.start.x, "start.x")?;
        finite(self.start.y, "start.y")?;
        finite(self.start.yaw_deg, "start.yaw_deg")?;
        finite(self.goal.x, "goal.x")?;
        finite(self.goal.y, "goal.y")?;
        pos(self.goal.radius, "goal.radius")?;
        let rect = |min: [f32; 2], max: [f32; 2], what: &str| {
            if min.iter().chain(max.iter()).any(|v| !v.is_finite()) || min[0] >= max[0] || min[1] >= max[1] {
                Err(format!("{what}: min must be below max and finite (got {min:?}..{max:?})"))
            } else {
                Ok(())
            }
        };
        for (i, h) in self.ground.holes.iter().enumerate() {
            rect(h.min, h.max, &format!("ground.holes[{i}]"))?;
            pos(h.depth, &format!("ground.holes[{i}].depth"))?;
        }
        for (i, s) in self.ground.steps.iter().enumerate() {
            rect(s.min, s.max, &format!("ground.steps[{i}]"))?;
            pos(s.height, &format!("ground.steps[{i}].height"))?;
        }
        for (i, r) in self.ground.ramps.iter().enumerate() {
            rect(r.min, r.max, &format!("ground.ramps[{i}]"))?;
            finite(r.rise, &format!("ground.ramps[{i}].rise"))?;
        }
        for (i, h) in self.ground.hills.iter().enumerate() {
            pos(h.radius, &format!("ground.hills[{i}].radius"))?;
            finite(h.height, &format!("ground.hills[{i}].height"))?;
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let what = format!("obstacles[{i}]");
            match &o.shape {
                Shape::Box { x, y, size, yaw_deg } => {
                    finite(*x + *y + *yaw_deg, &what)?;
                    for s in size {
                        pos(*s, &format!("{what}.size"))?;
                    }
                }
                Shape::Cylinder { x, y, radius, height } | Shape::Pole { x, y, radius, height } => {
                    finite(*x + *y, &what)?;
                    pos(*radius, &format!("{what}.radius"))?;
                    pos(*height, &format!("{what}.height"))?;
                }
                Shape::Wall { from, to, thickness, height } => {
                    finite(from[0] + from[1] + to[0] + to[1], &what)?;
                    if from == to {
                        return Err(format!("{what}: wall from and to are the same point"));
                    }
                    pos(*thickness, &format!("{what}.thickness"))?;
                    pos(*height, &format!("{what}.height"))?;
                }
            }
            if let Some(p) = &o.path {
                if p.waypoints.is_empty() {
                    return Err(format!("{what}.path: needs at least one waypoint"));
                }
                if p.waypoints.iter().flatten().any(|v| !v.is_finite()) {
                    return Err(format!("{what}.path: waypoint not finite"));
                }
                if !(p.speed.is_finite() && p.speed >= 0.0) {
                    return Err(format!("{what}.path.speed must be >= 0 (got {})", p.speed));
                }
                for (name, v) in [("dwell_s", p.dwell_s), ("start_s", p.start_s)] {
                    if !(v.is_finite() && v >= 0.0) {
                        return Err(format!("{what}.path.{name} must be >= 0 (got {v})"));
                    }
                }
            }
        }
        Ok(())
    }

    /// Obstacles as primitives at time `t` (s).
    pub fn prims_at(&self, t: f32, out: &mut Vec<Prim>) {
        out.clear();
        for o in &self.obstacles {
            out.push(o.shape.prim(o.path.as_ref().map(|p| p.position(t))));
        }
    }

    /// Whether the ground has any non-flat part the renderer must march through.
    pub fn has_height_field(&self) -> bool {
        !self.ground.ramps.is_empty() || !self.ground.hills.is_empty()
    }

    /// Height of the smooth ground (ramps + hills) at (x, y), ignoring holes and steps.
    pub fn smooth_height(&self, x: f32, y: f32) -> f32 {
        let mut h = 0.0;
        for r in &self.ground.ramps {
            if y >= r.min[1] && y <= r.max[1] && x >= r.min[0] {
                let end = r.plateau_end_x.unwrap_or(r.max[0]);
                if x <= r.max[0] {
                    h += r.rise * (x - r.min[0]) / (r.max[0] - r.min[0]);
                } else if x <= end {
                    h += r.rise;
                }
            }
        }
        for hl in &self.ground.hills {
            let d = ((x - hl.x).powi(2) + (y - hl.y).powi(2)).sqrt();
            if d < hl.radius {
                h += hl.height * 0.5 * (1.0 + (std::f32::consts::PI * d / hl.radius).cos());
            }
        }
        h
    }

    /// The hole (if any) containing (x, y).
    pub fn hole_at(&self, x: f32, y: f32) -> Option<&Hole> {
        self.ground.holes.iter().find(|h| x > h.min[0] && x < h.max[0] && y > h.min[1] && y < h.max[1])
    }

    /// Height of the surface the rover stands on at (x, y): steps, ramps and
    /// hills; `None` over a hole.
    pub fn support_height(&self, x: f32, y: f32) -> Option<f32> {
        if self.hole_at(x, y).is_some() {
            return None;
        }
        let step = self
            .ground
            .steps
            .iter()
            .filter(|s| x >= s.min[0] && x <= s.max[0] && y >= s.min[1] && y <= s.max[1])
            .map(|s| s.height)
            .fold(0.0f32, f32::max);
        Some(step + self.smooth_height(x, y))
    }
}

/// Worlds shipped with the simulator, by name: the paper's indoor course, the
/// scenario set and the ground set (ramps, hills, bumps, kerb, ditch, drop-offs, a low box).
pub const BUNDLED: &[(&str, &str)] = &[
    ("indoor_three", include_str!("../worlds/indoor_three.toml")),
    ("clutter", include_str!("../worlds/clutter.toml")),
    ("narrow_gap", include_str!("../worlds/narrow_gap.toml")),
    ("dead_end", include_str!("../worlds/dead_end.toml")),
    ("crossing", include_str!("../worlds/crossing.toml")),
    ("drop_off", include_str!("../worlds/drop_off.toml")),
    ("hill", include_str!("../worlds/hill.toml")),
    ("ramp_up_10", include_str!("../worlds/ramp_up_10.toml")),
    ("ramp_up_20", include_str!("../worlds/ramp_up_20.toml")),
    ("ramp_down_10", include_str!("../worlds/ramp_down_10.toml")),
    ("ramp_down_20", include_str!("../worlds/ramp_down_20.toml")),
    ("rolling_hills", include_str!("../worlds/rolling_hills.toml")),
    ("bumps", include_str!("../worlds/bumps.toml")),
    ("kerb", include_str!("../worlds/kerb.toml")),
    ("ditch", include_str!("../worlds/ditch.toml")),
    ("drop_off_round", include_str!("../worlds/drop_off_round.toml")),
    ("low_box", include_str!("../worlds/low_box.toml")),
    ("pedestrian_head_on", include_str!("../worlds/pedestrian_head_on.toml")),
    ("pedestrians_crossing", include_str!("../worlds/pedestrians_crossing.toml")),
    ("overtaking", include_str!("../worlds/overtaking.toml")),
    ("stop_and_start", include_str!("../worlds/stop_and_start.toml")),
    ("moving_box_clutter", include_str!("../worlds/moving_box_clutter.toml")),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_bundled_worlds_parse() {
        for (name, _) in BUNDLED {
            let w = World::bundled(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(&w.name, name);
        }
    }

    #[test]
    fn unknown_world_names_the_choices() {
        let e = World::bundled("nope").unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("indoor_three"), "{e}");
    }

    #[test]
    fn bad_world_is_a_clear_error() {
        let text = "name='x'\n[start]\nx=0\ny=0\n[goal]\nx=1\ny=0\n[[obstacles]]\nkind='box'\nx=1\ny=1\nsize=[0.5,-1,1]\n";
        let e = World::from_toml(text, "bad.toml").unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("obstacles[0].size"), "{e}");
        let e = World::from_toml("name = 3", "t.toml").unwrap_err().to_string();
        assert!(e.contains("t.toml"), "{e}");
    }

    #[test]
    fn ping_pong_path_goes_there_and_back() {
        let p = MotionPath { waypoints: vec![[0.0, 0.0], [2.0, 0.0]], speed: 1.0, mode: PathMode::PingPong, dwell_s: 0.0, start_s: 0.0 };
        assert_eq!(p.position(0.0), [0.0, 0.0]);
        assert!((p.position(1.0)[0] - 1.0).abs() < 1e-5);
        assert!((p.position(3.0)[0] - 1.0).abs() < 1e-5);
        assert!((p.position(4.0)[0] - 0.0).abs() < 1e-5);
        let l = MotionPath { mode: PathMode::Loop, ..p };
        assert!((l.position(3.0)[0] - 1.0).abs() < 1e-5, "loop comes back along the closing segment");
    }

    #[test]
    fn dwell_start_and_once_paths() {
        let p = MotionPath { waypoints: vec![[0.0, 0.0], [2.0, 0.0]], speed: 1.0, mode: PathMode::PingPong, dwell_s: 1.0, start_s: 0.5 };
        assert_eq!(p.position(0.4), [0.0, 0.0], "waits before setting off");
        assert!((p.position(1.5)[0] - 1.0).abs() < 1e-5);
        assert_eq!(p.position(3.0), [2.0, 0.0], "stands at the waypoint");
        assert_eq!(p.velocity(3.0), [0.0, 0.0]);
        assert!((p.position(4.0)[0] - 1.5).abs() < 1e-5, "and comes back");
        assert!((p.velocity(4.0)[0] + 1.0).abs() < 1e-3);
        let once = MotionPath { mode: PathMode::Once, dwell_s: 0.0, start_s: 0.0, ..p };
        assert_eq!(once.position(10.0), [2.0, 0.0], "stays at the end");
        assert!((once.velocity(1.0)[0] - 1.0).abs() < 1e-3);
        let bad = World::from_toml(
            "name = \"b\"\n[start]\nx = 0.0\ny = 0.0\n[goal]\nx = 1.0\ny = 0.0\n[[obstacles]]\nkind = \"pole\"\nx = 1.0\ny = 1.0\n[obstacles.path]\nwaypoints = [[1.0, 1.0]]\nspeed = 1.0\ndwell_s = -1.0\n",
            "bad.toml",
        );
        assert!(bad.unwrap_err().to_string().contains("obstacles[0].path.dwell_s"));
    }

    #[test]
    fn support_height_sees_steps_ramps_and_holes() {
        let text = r#"
name = "g"
[start]
x = 0
y = 0
[goal]
x = 5
y = 0
[[ground.holes]]
min = [3, -1]
max = [4, 1]
depth = 1
[[ground.steps]]
min = [1, -1]
max = [2, 1]
height = 0.05
[[ground.ramps]]
min = [5, -1]
max = [6, 1]
rise = 0.2
"#;
        let w = World::from_toml(text, "g").unwrap();
        assert_eq!(w.support_height(0.0, 0.0), Some(0.0));
        assert_eq!(w.support_height(1.5, 0.0), Some(0.05));
        assert_eq!(w.support_height(3.5, 0.0), None);
        assert!((w.support_height(5.5, 0.0).unwrap() - 0.1).abs() < 1e-6);
    }
}
