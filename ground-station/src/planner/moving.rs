//! Moving obstacles in the plan: each confirmed moving track's predicted
//! path (constant velocity over `prediction_horizon_s`) limits the sectors
//! whose footprint could meet it there, and an obstacle coming at a stopped
//! rover makes it back off.
//!
//! A predicted position limits a sector where the rover, driving it at top
//! speed once the command acts, would be there at the same time: a walker
//! crossing far ahead does not block the way unless the rover would meet it,
//! and a sector that drives into a walker's path is closed short of the
//! meeting point. Where the obstacle is now limits the sector as a still one
//! would. The plan is remade every frame, so a rover slower than top speed
//! sees the meeting point move with it.

use protocol::messages::{Pose2D, Twist};

use super::Planner;

/// How far back along a moving obstacle's path (s) its still trail is forgotten:
/// about as long as a track takes to be confirmed and labelled moving.
const TRAIL_S: f32 = 1.5;
/// Room round the trail's discs (m): the depth noise at the obstacle's edge.
const TRAIL_MARGIN_M: f32 = 0.1;

/// A tracked moving obstacle as the planner sees it (rover frame at capture).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovingObstacle {
    pub track_id: u64,
    /// Centre (m).
    pub position: [f32; 2],
    /// Velocity over the ground, in rover-frame axes (m/s).
    pub velocity: [f32; 2],
    /// Radius round the centre that holds the obstacle (m).
    pub radius_m: f32,
}

impl MovingObstacle {
    /// Centre `t` seconds after capture.
    pub fn at(&self, t: f32) -> [f32; 2] {
        [self.position[0] + self.velocity[0] * t, self.position[1] + self.velocity[1] * t]
    }
}

/// Per sector, what moving obstacles leave of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct MovingClearance {
    /// Distance the footprint's front can travel before a predicted position (m).
    pub clearance_m: f32,
    /// Speed at which the obstacle that limits it comes towards the rover along the sector (m/s, ≥ 0).
    pub closing_mps: f32,
}

impl Planner {
    /// Fills `self.moving_clear`, one per sector.
    pub(super) fn moving_clearance(&mut self, sectors: &[f32], moving: &[MovingObstacle], latency_s: f32) {
        let p = self.params;
        let hw = p.half_width();
        let front = p.footprint_length_m / 2.0;
        let step = p.prediction_step_s;
        let steps = (p.prediction_horizon_s / step).ceil() as usize;
        let lead = latency_s.max(0.0) + p.reaction_s;
        self.moving_clear.clear();
        for &th in sectors {
            let (s, c) = th.sin_cos();
            let mut best = MovingClearance { clearance_m: p.lookahead_m, closing_mps: 0.0 };
            for m in moving {
                let closing = (-(m.velocity[0] * c + m.velocity[1] * s)).max(0.0);
                for k in 0..=steps {
                    let t = k as f32 * step;
                    let o = m.at(t);
                    let along = o[0] * c + o[1] * s;
                    let lateral = -o[0] * s + o[1] * c;
                    if lateral.abs() > hw + m.radius_m {
                        continue;
                    }
                    let gap = (along - front - m.radius_m).max(0.0);
                    if k == 0 {
                        // Where it is now limits the sector like a still obstacle.
                        if along > 0.0 && gap < best.clearance_m {
                            best = MovingClearance { clearance_m: gap, closing_mps: closing };
                        }
                        continue;
                    }
                    // Where the rover would be then, driving the sector at top speed
                    // once the command acts: the first instant the footprint would
                    // meet the obstacle closes the sector there.
                    let rover = p.max_linear_mps * (t - lead).max(0.0);
                    if (along - rover).abs() <= front + m.radius_m + p.margin_m {
                        if gap < best.clearance_m {
                            best = MovingClearance { clearance_m: gap, closing_mps: closing };
                        }
                        break;
                    }
                }
            }
            self.moving_clear.push(best);
        }
    }

    /// Forgets what the short memory and the local map hold along each moving
    /// obstacle's recent path (where it was before it was known to move): a
    /// trail of still points behind a walker would block the way it cleared.
    pub(super) fn forget_trails(&mut self, pose: Option<Pose2D>, moving: &[MovingObstacle]) {
        let Some(pose) = pose else { return };
        if moving.is_empty() {
            return;
        }
        let body = pose.frame();
        let step = self.params.prediction_step_s;
        let steps = (TRAIL_S / step).ceil() as usize;
        let mut discs = Vec::with_capacity(moving.len() * (steps + 1));
        for m in moving {
            for k in 0..=steps {
                discs.push((body.to_odom(m.at(-(k as f32) * step)), m.radius_m + TRAIL_MARGIN_M));
            }
        }
        let inside = |xy: [f32; 2]| discs.iter().any(|(o, r)| (xy[0] - o[0]).hypot(xy[1] - o[1]) <= *r);
        self.memory.retain(|m| m.hazard || !inside(m.xy));
        self.local_map.forget_obstacles_where(inside);
    }

    /// The speed that still stops within `d` of an obstacle closing at `c` m/s:
    /// the gap shrinks by `(v + c)` over the latency `L` and by `c` more while
    /// braking, so `vL + v²/2a + c(L + v/a) ≤ d`:
    /// **`v ≤ sqrt((aL + c)² + 2a(d − cL)) − (aL + c)`**.
    pub fn safe_speed_closing(&self, d: f32, latency_s: f32, closing_mps: f32) -> f32 {
        let a = self.params.decel_mps2;
        let l = latency_s.max(0.0) + self.params.reaction_s;
        let c = closing_mps.max(0.0);
        let k = a * l + c;
        let disc = k * k + 2.0 * a * (d - c * l);
        if d <= 0.0 || disc <= 0.0 {
            return 0.0;
        }
        (disc.sqrt() - k).max(0.0)
    }

    /// Whether a moving obstacle ahead will reach the stopped rover's
    /// footprint within `yield_ttc_s`.
    pub(super) fn threatened(&self, moving: &[MovingObstacle]) -> bool {
        let p = self.params;
        let reach = (p.footprint_length_m.powi(2) + p.footprint_width_m.powi(2)).sqrt() / 2.0 + p.margin_m;
        let step = p.prediction_step_s;
        let steps = (p.yield_ttc_s / step).ceil() as usize;
        moving.iter().filter(|m| m.position[0] > 0.0).any(|m| {
            (0..=steps).any(|k| {
                let o = m.at(k as f32 * step);
                o[0].hypot(o[1]) < reach + m.radius_m
            })
        })
    }

    /// The way out of a moving obstacle's path while boxed in: standing, or
    /// backing off at `reverse_mps` as far as the room behind allows, whichever
    /// meets every mover's predicted path latest over `yield_ttc_s` (or, meeting
    /// none, keeps furthest from them). Standing wins ties: backing off has to
    /// gain half a step of time or `margin_m` of room. (Edging forward along a
    /// sector as a third choice changed no outcome in the bundled worlds.)
    pub(super) fn evade(&self, input: &super::PlanInput<'_>) -> Twist {
        let p = self.params;
        let speed = p.reverse_mps.min(p.max_linear_mps);
        if speed <= 0.0 {
            return Twist::STOP;
        }
        let lead = input.latency_s.max(0.0) + p.reaction_s;
        let step = p.prediction_step_s;
        let steps = (p.yield_ttc_s / step).ceil() as usize;
        let body = (p.footprint_length_m.powi(2) + p.footprint_width_m.powi(2)).sqrt() / 2.0;
        // (time of the first contact, least room) moving along `dir` for at most `limit_m`.
        let outcome = |dir: [f32; 2], limit_m: f32| {
            let mut least = f32::INFINITY;
            for k in 0..=steps {
                let t = k as f32 * step;
                let d = (speed * (t - lead).max(0.0)).min(limit_m.max(0.0));
                let r = [dir[0] * d, dir[1] * d];
                for m in input.moving {
                    let o = m.at(t);
                    least = least.min((o[0] - r[0]).hypot(o[1] - r[1]) - m.radius_m - body);
                }
                if least < 0.0 {
                    return (t, least);
                }
            }
            (f32::INFINITY, least)
        };
        let better = |a: (f32, f32), b: (f32, f32)| if a.0 == b.0 { a.1 > b.1 + p.margin_m } else { a.0 > b.0 + step * 0.5 };
        let mut best = (outcome([0.0, 0.0], 0.0), Twist::STOP);
        let behind = self.room_behind(input.pose);
        if behind >= p.reverse_room_m {
            let o = outcome([-1.0, 0.0], behind);
            if better(o, best.0) {
                best = (o, Twist { linear_mps: -speed, angular_radps: 0.0 });
            }
        }
        best.1
    }

    /// Room behind the rover (m): how far its footprint can back up before
    /// meeting an obstacle or hazard it remembers, in the short memory or the
    /// local map (it has no camera behind; what it drove through moments ago
    /// is the best knowledge it has). None without odometry.
    pub(super) fn room_behind(&self, pose: Option<Pose2D>) -> f32 {
        let p = self.params;
        let Some(pose) = pose else { return 0.0 };
        let hw = p.half_width();
        let back = p.footprint_length_m / 2.0;
        let remembered = self.merged.iter().filter(|q| q[0] < 0.0 && q[1].abs() <= hw).map(|q| -q[0] - back).fold(p.lookahead_m, f32::min);
        remembered.min(self.local_map.room_behind(pose, hw) - back).max(0.0)
    }
}
