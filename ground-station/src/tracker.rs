//! Multi-object tracking of obstacles in the odometry frame: one
//! constant-velocity Kalman filter per track, restarted at a step in velocity
//! (a stop, a start, a turn: [`manoeuvre`]), association by Mahalanobis
//! distance inside a χ² gate (nearest pairs first), and k-of-n confirmation,
//! so a one-frame ghost never becomes a track.
//!
//! The station feeds it each frame's cluster centres (`DetectAndPlan`), and
//! the planner plans with the confirmed moving tracks' predicted paths.

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};
use serde::{Deserialize, Serialize};

pub mod manoeuvre;

/// Parameters of [`Tracker`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerParams {
    /// Standard deviation of a measured obstacle centre (m).
    pub measurement_sigma_m: f32,
    /// White-noise acceleration of the motion model (m/s²): how fast a track may change velocity.
    pub accel_sigma_mps2: f32,
    /// Gate: squared Mahalanobis distance (χ², 2 degrees of freedom; 9.21 keeps 99 %).
    pub gate_chi2: f32,
    /// A track is confirmed after `confirm_hits` detections within its last `confirm_window` frames.
    pub confirm_hits: u32,
    pub confirm_window: u32,
    /// A confirmed track unseen this long is dropped (s); a tentative one at its first miss.
    pub max_unseen_s: f32,
    /// A track is labelled moving when the straight-line fit to its last
    /// `label_window_s` of measured positions is faster than this (m/s) and
    /// its motion is significant at `moving_confidence` against standing
    /// still (an F-test whose noise is the fit's own scatter, so it needs no
    /// assumed noise level); it stays moving until that speed falls below half this.
    pub moving_speed_mps: f32,
    pub moving_confidence: f32,
    pub label_window_s: f32,
    /// A still track that moved within this long (s) is planned as if it may
    /// set off again the way it went.
    pub resume_within_s: f32,
    /// Obstacles larger than this radius (m) are not tracked: a wall seen in
    /// part has a centre that slides along it as more comes into view.
    pub max_radius_m: f32,
    /// Nor thinner than this (m): a pole does not walk, and a face seen edge-on
    /// (a sliver whose visible part slides along the face) is no pedestrian.
    pub min_radius_m: f32,
    /// Nor one spread along the camera's line of sight more than this times
    /// across it: no solid body shows such a surface, but the mixed ("flying")
    /// pixels at a depth edge do, and so does a face seen at a grazing angle,
    /// whose visible part slides along it as the camera moves.
    pub max_depth_spread_ratio: f32,
    /// A body cut by the side of the image (a pedestrian coming in from the
    /// side, too near ever to be wholly in view) is measured from its inner
    /// side, the edge it moves with, as a body of this radius (m). The guess
    /// is off by a constant, not by noise: the track follows the cut
    /// measurements as it does whole ones, and when it goes from one kind to
    /// the other it jumps to the new one (within this much more of its
    /// prediction) and keeps its velocity.
    pub cut_radius_m: f32,
    /// A step in a track's velocity (a stop, a start, a turn) that the
    /// positions measured since its last one show at this confidence restarts
    /// its filter there ([`manoeuvre::detect`]): the constant-velocity model
    /// would follow it only 5 or 6 frames late.
    pub manoeuvre_confidence: f32,
}

impl Default for TrackerParams {
    fn default() -> Self {
        TrackerParams {
            measurement_sigma_m: 0.05,
            accel_sigma_mps2: 1.5,
            gate_chi2: 9.21,
            confirm_hits: 3,
            confirm_window: 5,
            max_unseen_s: 2.0,
            moving_speed_mps: 0.15,
            moving_confidence: 0.99,
            label_window_s: 0.4,
            max_radius_m: 0.8,
            min_radius_m: 0.05,
            resume_within_s: 5.0,
            max_depth_spread_ratio: 1.0,
            cut_radius_m: 0.25,
            manoeuvre_confidence: 0.999,
        }
    }
}

impl TrackerParams {
    /// Checks every value (errors name the parameter as `tracker.<field>`).
    pub fn validate(&self) -> Result<(), crate::planner::PlannerParamError> {
        let err = |name: &'static str, problem: String| Err(crate::planner::PlannerParamError { name, problem });
        for (name, v) in [
            ("tracker.measurement_sigma_m", self.measurement_sigma_m),
            ("tracker.accel_sigma_mps2", self.accel_sigma_mps2),
            ("tracker.gate_chi2", self.gate_chi2),
            ("tracker.max_unseen_s", self.max_unseen_s),
            ("tracker.moving_speed_mps", self.moving_speed_mps),
            ("tracker.label_window_s", self.label_window_s),
            ("tracker.max_radius_m", self.max_radius_m),
            ("tracker.resume_within_s", self.resume_within_s),
            ("tracker.max_depth_spread_ratio", self.max_depth_spread_ratio),
            ("tracker.cut_radius_m", self.cut_radius_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(name, format!("must be > 0 and finite, got {v}"));
            }
        }
        for (name, v) in [("tracker.moving_confidence", self.moving_confidence), ("tracker.manoeuvre_confidence", self.manoeuvre_confidence)] {
            if !(v > 0.0 && v < 1.0) {
                return err(name, format!("must be between 0 and 1 (exclusive), got {v}"));
            }
        }
        if !(self.min_radius_m >= 0.0 && self.min_radius_m < self.max_radius_m) {
            return err("tracker.min_radius_m", format!("must be >= 0 and below max_radius_m ({}), got {}", self.max_radius_m, self.min_radius_m));
        }
        if self.confirm_hits == 0 || self.confirm_window < self.confirm_hits || self.confirm_window > 32 {
            return err("tracker.confirm_hits", format!("need 1 <= confirm_hits <= confirm_window <= 32, got {} of {}", self.confirm_hits, self.confirm_window));
        }
        Ok(())
    }
}

/// One obstacle as measured in one frame (odometry frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Centre (m).
    pub xy: [f32; 2],
    /// Radius of a circle round the centre that holds what was seen (m).
    pub radius_m: f32,
    /// Cut by the side of the image: the centre is a guess from the inner
    /// side ([`TrackerParams::cut_radius_m`]).
    pub cut: bool,
}

impl Measurement {
    /// A point-sized measurement at `xy`, seen whole.
    pub fn at(xy: [f32; 2]) -> Measurement {
        Measurement { xy, radius_m: 0.0, cut: false }
    }
}

/// One tracked obstacle.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Stable for the track's life; never reused.
    pub id: u64,
    /// The largest radius measured (m): a side seen first grows into the whole.
    pub radius_m: f32,
    /// Frames since the track began (its first detection is frame 1).
    pub frames: u32,
    /// The moving/stationary label, with hysteresis (see [`Track::is_moving`]).
    moving: bool,
    /// The velocity it last moved with (the fastest of its last stretch of moving), and when it stopped (see [`Track::may_resume`]).
    last_moving_velocity: Option<[f32; 2]>,
    stopped_at_s: f64,
    /// The measured positions of the last `label_window_s` (at most
    /// [`LABEL_WINDOW_MAX`]), oldest first: time (s) and position; all of
    /// them of the kind of the last measurement (`cut` or whole), since the
    /// two are measured differently and a switch is a jump, not motion.
    recent: Vec<(f64, [f32; 2])>,
    /// The measured positions since the last step in velocity (at most
    /// [`SEGMENT_MAX`]; those before a step in the measured position moved by
    /// its jump), of the kind of the last measurement, for [`manoeuvre::detect`].
    segment: Vec<(f64, [f32; 2])>,
    /// The last measurement was of a body cut by the side of the image.
    cut: bool,
    /// State `[x, y, vx, vy]` (odometry frame, m and m/s) and its covariance.
    x: Vector4<f32>,
    p: Matrix4<f32>,
    /// Frames with a detection, newest in bit 0.
    hits: u32,
    pub confirmed: bool,
    /// Time of the last detection (s).
    pub last_seen_s: f64,
}

impl Track {
    pub fn position(&self) -> [f32; 2] {
        [self.x[0], self.x[1]]
    }
    pub fn velocity(&self) -> [f32; 2] {
        [self.x[2], self.x[3]]
    }
    /// One standard deviation of the speed (m/s), from the velocity covariance.
    pub fn speed_sigma(&self) -> f32 {
        (0.5 * (self.p[(2, 2)] + self.p[(3, 3)])).max(0.0).sqrt()
    }
    /// Moving: see [`TrackerParams::moving_speed_mps`]. The label follows
    /// what was measured, not the filter's velocity, whose uncertainty is
    /// mostly the motion model's allowance for turning and stopping; an
    /// unseen track keeps the label it had.
    pub fn is_moving(&self) -> bool {
        self.moving
    }

    /// Where the constant-velocity model puts it `dt_s` from its last update.
    pub fn predicted(&self, dt_s: f32) -> [f32; 2] {
        [self.x[0] + self.x[2] * dt_s, self.x[1] + self.x[3] * dt_s]
    }

    /// A still track that moved before, stopped less than `within_s` ago:
    /// the velocity it may set off with again (a pedestrian waiting, a cart
    /// that paused), for the planner to keep out of that way.
    pub fn may_resume(&self, now_s: f64, within_s: f32) -> Option<[f32; 2]> {
        self.last_moving_velocity.filter(|_| !self.moving && now_s - self.stopped_at_s <= within_s as f64)
    }

    /// The segment with this measurement added (the oldest dropped at [`SEGMENT_MAX`]).
    fn segment_with(&mut self, time_s: f64, xy: [f32; 2]) -> &[(f64, [f32; 2])] {
        if self.segment.len() == SEGMENT_MAX {
            self.segment.remove(0);
        }
        self.segment.push((time_s, xy));
        &self.segment
    }

    fn update_label(&mut self, params: &TrackerParams, time_s: f64) {
        let was = self.moving;
        if self.hits & 1 == 1 {
            if let Some((speed, f)) = line_fit_motion(&self.recent) {
                self.moving = if was {
                    speed > 0.5 * params.moving_speed_mps
                } else {
                    speed > params.moving_speed_mps && f > f_critical_2(self.recent.len() * 2 - 4, params.moving_confidence)
                };
            }
        }
        let v = self.x[2].hypot(self.x[3]);
        if self.moving && self.confirmed {
            // The fastest of this stretch of moving: the filter lags a stop, so its last estimates are too slow.
            let fastest = self.last_moving_velocity.filter(|l| was && l[0].hypot(l[1]) > v);
            self.last_moving_velocity = Some(fastest.unwrap_or(self.velocity()));
        } else if was {
            self.stopped_at_s = time_s;
        }
    }
}

/// The most measured positions a track keeps for its label.
pub const LABEL_WINDOW_MAX: usize = 32;
/// The most measured positions tested for a step in velocity (2 s at 15 fps).
pub const SEGMENT_MAX: usize = 32;

/// The least-squares straight line through timed 2-D positions: its velocity
/// (m/s), its residual sum of squares (both axes, m²) and Σ(t − t̄)² (s²).
/// None with fewer than three positions or no time between them.
fn line_fit(recent: &[(f64, [f32; 2])]) -> Option<([f64; 2], f64, f64)> {
    let n = recent.len();
    if n < 3 {
        return None;
    }
    let t0 = recent[0].0;
    let nf = n as f64;
    let tm = recent.iter().map(|(t, _)| t - t0).sum::<f64>() / nf;
    let pm = [0, 1].map(|a| recent.iter().map(|(_, p)| p[a] as f64).sum::<f64>() / nf);
    let stt: f64 = recent.iter().map(|(t, _)| (t - t0 - tm).powi(2)).sum();
    if stt <= 1e-12 {
        return None;
    }
    let v = [0, 1].map(|a| recent.iter().map(|(t, p)| (t - t0 - tm) * (p[a] as f64 - pm[a])).sum::<f64>() / stt);
    let rss: f64 = recent.iter().map(|(t, p)| (0..2).map(|a| (p[a] as f64 - pm[a] - v[a] * (t - t0 - tm)).powi(2)).sum::<f64>()).sum();
    Some((v, rss, stt))
}

/// The least-squares line through timed 2-D positions ([`line_fit`]): its
/// speed (m/s) and the F statistic of its motion against standing still,
/// F(2, 2n − 4) (what the slope explains, per degree of freedom, over the
/// scatter round the line).
fn line_fit_motion(recent: &[(f64, [f32; 2])]) -> Option<(f32, f32)> {
    let (v, rss, stt) = line_fit(recent)?;
    let explained = (v[0] * v[0] + v[1] * v[1]) * stt;
    // A floor of 1 mm² per coordinate under the scatter: positions that sit exactly on a line
    // (a simulator without noise) must not make a crawl significant.
    let scatter = (rss / (2.0 * recent.len() as f64 - 4.0)).max(1e-6);
    Some((v[0].hypot(v[1]) as f32, ((explained / 2.0) / scatter) as f32))
}

/// The F(2, d) value exceeded with probability 1 − `confidence` (for two
/// numerator degrees of freedom the tail is (1 + 2f/d)^(−d/2), so this is exact).
fn f_critical_2(d: usize, confidence: f32) -> f32 {
    let d = d.max(1) as f64;
    let alpha = (1.0 - confidence as f64).clamp(1e-9, 1.0);
    (d / 2.0 * (alpha.powf(-2.0 / d) - 1.0)) as f32
}

/// The tracks and the filter that keeps them.
#[derive(Debug, Clone)]
pub struct Tracker {
    params: TrackerParams,
    tracks: Vec<Track>,
    next_id: u64,
    time_s: Option<f64>,
    /// Per detection of the last update: the id of the track it updated or began.
    assigned: Vec<u64>,
}

impl Tracker {
    pub fn new(params: TrackerParams) -> Result<Tracker, crate::planner::PlannerParamError> {
        params.validate()?;
        Ok(Tracker { params, tracks: Vec::new(), next_id: 1, time_s: None, assigned: Vec::new() })
    }

    /// All live tracks, tentative ones included (see [`Track::confirmed`]).
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    /// The covariance of a measurement's error.
    fn noise(&self) -> Matrix2<f32> {
        Matrix2::identity() * (self.params.measurement_sigma_m * self.params.measurement_sigma_m)
    }

    /// What a measurement may be off a track's prediction by, besides the
    /// track's own uncertainty: the noise, and `cut_radius_m` more each way
    /// where it is of the other kind than the track's last (cut or whole).
    fn gate_noise(&self, t: &Track, m: &Measurement) -> Matrix2<f32> {
        let jump = if t.cut != m.cut { self.params.cut_radius_m * self.params.cut_radius_m } else { 0.0 };
        self.noise() + Matrix2::identity() * jump
    }

    /// Every (track, detection) pair inside the gate, by Mahalanobis distance, nearest first.
    fn gated_pairs(&self, detections: &[Measurement]) -> Vec<(f32, usize, usize)> {
        let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
        for (ti, t) in self.tracks.iter().enumerate() {
            for (di, d) in detections.iter().enumerate() {
                let s = t.p.fixed_view::<2, 2>(0, 0) + self.gate_noise(t, d);
                let Some(si) = s.try_inverse() else { continue };
                let y = Vector2::new(d.xy[0] - t.x[0], d.xy[1] - t.x[1]);
                let m = (y.transpose() * si * y)[0];
                if m <= self.params.gate_chi2 {
                    pairs.push((m, ti, di));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        pairs
    }

    /// Takes one frame's obstacles (odometry frame) measured at `time_s`, and
    /// returns, per detection, the id of the track it updated or began (0 for
    /// none: a piece of a tracked body that no track took). A frame older
    /// than the last is ignored (no ids). A repeat of the last frame's time
    /// changes nothing but the assignment.
    pub fn update(&mut self, time_s: f64, detections: &[Measurement]) -> &[u64] {
        self.assigned.clear();
        let dt = match self.time_s {
            Some(t) if time_s < t => return &self.assigned,
            Some(t) if time_s == t => {
                // The same instant again (a re-sent frame): name the tracks, change nothing.
                let pairs = self.gated_pairs(detections);
                self.assigned.resize(detections.len(), 0);
                let mut used = vec![false; self.tracks.len()];
                for (_, ti, di) in pairs {
                    if !used[ti] && self.assigned[di] == 0 {
                        used[ti] = true;
                        self.assigned[di] = self.tracks[ti].id;
                    }
                }
                return &self.assigned;
            }
            Some(t) => (time_s - t) as f32,
            None => 0.0,
        };
        self.time_s = Some(time_s);
        let pr = self.params;
        // Predict: constant velocity, white-noise acceleration.
        let f = Matrix4::new(1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let q = {
            let (d2, d3, d4) = (dt * dt, dt * dt * dt / 2.0, dt * dt * dt * dt / 4.0);
            let a = pr.accel_sigma_mps2 * pr.accel_sigma_mps2;
            Matrix4::new(d4, 0.0, d3, 0.0, 0.0, d4, 0.0, d3, d3, 0.0, d2, 0.0, 0.0, d3, 0.0, d2) * a
        };
        for t in &mut self.tracks {
            t.x = f * t.x;
            t.p = f * t.p * f.transpose() + q;
            t.hits <<= 1;
        }
        // Associate: every gated (track, detection) pair by Mahalanobis distance, nearest first.
        let pairs = self.gated_pairs(detections);
        let (mut track_used, mut det_used) = (vec![false; self.tracks.len()], vec![false; detections.len()]);
        self.assigned.resize(detections.len(), 0);
        for (_, ti, di) in pairs {
            if track_used[ti] || det_used[di] {
                continue;
            }
            track_used[ti] = true;
            det_used[di] = true;
            let r = self.noise();
            let t = &mut self.tracks[ti];
            let d = &detections[di];
            self.assigned[di] = t.id;
            t.radius_m = t.radius_m.max(d.radius_m);
            if t.cut != d.cut || (t.cut && time_s - t.last_seen_s > pr.label_window_s as f64) {
                // Measured the other way now (whole after cut, or cut after whole): the
                // centre's guess changed, the body did not move. Jump to the new
                // measurement, keep the velocity.
                t.x[0] = d.xy[0];
                t.x[1] = d.xy[1];
                t.p.fixed_view_mut::<2, 4>(0, 0).fill(0.0);
                t.p.fixed_view_mut::<4, 2>(0, 0).fill(0.0);
                t.p.fixed_view_mut::<2, 2>(0, 0).copy_from(&r);
                t.segment.clear();
                t.segment.push((time_s, d.xy));
            } else if let Some(c) = manoeuvre::detect(t.segment_with(time_s, d.xy), pr.manoeuvre_confidence)
                .filter(|c| c.contradicts([t.x[2], t.x[3]], pr.gate_chi2))
            {
                // A step the filter has not followed. In velocity: the filter restarts
                // at the step, as if it had begun there knowing nothing of the velocity,
                // with what was measured since. In the measured position: it takes the
                // fit with the jump, and the positions before it are moved by the jump;
                // its velocity is no surer than it was (were the step one of velocity
                // taken for a jump, the fit's slope would mix the two velocities).
                let var = r[(0, 0)] as f64;
                let [pp, pv, vv] = c.unit_covariance.map(|u| (u * var) as f32);
                let vv = match c.step {
                    manoeuvre::Step::Velocity => vv,
                    manoeuvre::Step::Position => vv.max(t.p[(2, 2)]).max(t.p[(3, 3)]),
                };
                t.x = Vector4::new(c.position[0], c.position[1], c.velocity[0], c.velocity[1]);
                t.p = Matrix4::new(pp, 0.0, pv, 0.0, 0.0, pp, 0.0, pv, pv, 0.0, vv, 0.0, 0.0, pv, 0.0, vv);
                match c.step {
                    manoeuvre::Step::Velocity => drop(t.segment.drain(..c.knot)),
                    manoeuvre::Step::Position => t.segment[..c.knot].iter_mut().for_each(|(_, p)| *p = [p[0] + c.jump[0], p[1] + c.jump[1]]),
                }
            } else {
                let s = t.p.fixed_view::<2, 2>(0, 0) + r;
                let Some(si) = s.try_inverse() else { continue };
                let k = t.p.fixed_view::<4, 2>(0, 0) * si;
                let y = Vector2::new(d.xy[0] - t.x[0], d.xy[1] - t.x[1]);
                t.x += k * y;
                let mut h = nalgebra::Matrix2x4::zeros();
                h[(0, 0)] = 1.0;
                h[(1, 1)] = 1.0;
                t.p = (Matrix4::identity() - k * h) * t.p;
            }
            t.hits |= 1;
            t.last_seen_s = time_s;
            t.recent.retain(|(ts, _)| time_s - ts < pr.label_window_s as f64 && t.cut == d.cut);
            t.cut = d.cut;
            if t.recent.len() == LABEL_WINDOW_MAX {
                t.recent.remove(0);
            }
            t.recent.push((time_s, d.xy));
            let window = if pr.confirm_window >= 32 { u32::MAX } else { (1u32 << pr.confirm_window) - 1 };
            if (t.hits & window).count_ones() >= pr.confirm_hits {
                t.confirmed = true;
            }
        }
        for t in &mut self.tracks {
            t.frames += 1;
            t.update_label(&pr, time_s);
        }
        // Tentative tracks go at their first miss; confirmed ones after max_unseen_s.
        self.tracks.retain(|t| t.hits & 1 == 1 || (t.confirmed && time_s - t.last_seen_s <= pr.max_unseen_s as f64));
        // New tentative tracks: position measured, velocity unknown (a walker's pace as 1 σ).
        // Not from a detection inside a tracked body, or one begun this frame (a piece of
        // it the clustering split off): two bodies do not overlap.
        for (di, d) in detections.iter().enumerate().filter(|(i, _)| !det_used[*i]) {
            if self.tracks.iter().any(|t| (d.xy[0] - t.x[0]).hypot(d.xy[1] - t.x[1]) < t.radius_m.max(d.radius_m)) {
                continue;
            }
            self.assigned[di] = self.next_id;
            let mut p = Matrix4::zeros();
            p[(0, 0)] = pr.measurement_sigma_m * pr.measurement_sigma_m;
            p[(1, 1)] = p[(0, 0)];
            p[(2, 2)] = 1.0;
            p[(3, 3)] = 1.0;
            self.tracks.push(Track {
                id: self.next_id,
                radius_m: d.radius_m,
                frames: 1,
                moving: false,
                last_moving_velocity: None,
                stopped_at_s: time_s,
                recent: vec![(time_s, d.xy)],
                segment: vec![(time_s, d.xy)],
                cut: d.cut,
                x: Vector4::new(d.xy[0], d.xy[1], 0.0, 0.0),
                p,
                hits: 1,
                confirmed: pr.confirm_hits == 1,
                last_seen_s: time_s,
            });
            self.next_id += 1;
        }
        &self.assigned
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn noisy(rng: &mut ChaCha8Rng, p: [f32; 2]) -> Measurement {
        // ±0.05 m uniform noise: within the measurement sigma's spirit.
        Measurement::at([p[0] + rng.gen_range(-0.05..0.05), p[1] + rng.gen_range(-0.05..0.05)])
    }

    fn at(p: [f32; 2]) -> [Measurement; 1] {
        [Measurement::at(p)]
    }

    #[test]
    fn a_walker_is_tracked_with_its_velocity_and_a_box_stands_still() {
        let params = TrackerParams::default();
        let mut tr = Tracker::new(params).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for i in 0..45 {
            let t = i as f64 / 15.0;
            let walker = [3.0 - 0.6 * t as f32, 0.2];
            tr.update(t, &[noisy(&mut rng, walker), noisy(&mut rng, [2.0, -1.0])]);
        }
        let confirmed: Vec<&Track> = tr.tracks().iter().filter(|t| t.confirmed).collect();
        assert_eq!(confirmed.len(), 2, "{:?}", tr.tracks());
        let walker = confirmed.iter().find(|t| t.position()[1] > 0.0).unwrap();
        let v = walker.velocity();
        assert!((v[0] + 0.6).abs() < 0.1 && v[1].abs() < 0.1, "walker velocity {v:?}");
        assert!(walker.is_moving());
        let still = confirmed.iter().find(|t| t.position()[1] < 0.0).unwrap();
        assert!(still.velocity()[0].hypot(still.velocity()[1]) < 0.1 && !still.is_moving(), "{still:?}");
        assert_eq!((confirmed[0].id.min(confirmed[1].id), confirmed[0].id.max(confirmed[1].id)), (1, 2), "ids are stable from the first frame");
    }

    #[test]
    fn ids_per_detection_and_a_label_that_follows_stop_and_start() {
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let first = tr.update(0.0, &[Measurement { xy: [2.0, 0.0], radius_m: 0.2, cut: false }, Measurement::at([5.0, 5.0])]).to_vec();
        assert_eq!(first, vec![1, 2]);
        // Moves at 0.5 m/s for 2 s, stands for 2 s, moves again.
        let mut y = 0.0f32;
        let mut labels = Vec::new();
        let mut resume = None;
        for i in 1..90 {
            let t = i as f32 / 15.0;
            if !(2.0..4.0).contains(&t) {
                y += 0.5 / 15.0;
            }
            let ids = tr.update(t as f64, &[Measurement { xy: noisy(&mut rng, [2.0, y]).xy, radius_m: 0.3, cut: false }]).to_vec();
            assert_eq!(ids, vec![1], "frame {i}: the same track all along");
            labels.push((t, tr.tracks()[0].is_moving()));
            if i == 55 {
                resume = tr.tracks()[0].may_resume(t as f64, 5.0);
                assert!(tr.tracks()[0].may_resume(t as f64 + 6.0, 5.0).is_none(), "not after resume_within_s");
            }
        }
        let track = &tr.tracks()[0];
        assert_eq!((track.radius_m, track.frames), (0.3, 90));
        let moving_in = |a: f32, b: f32| labels.iter().filter(|(t, _)| (a..b).contains(t)).all(|(_, m)| *m);
        let still_in = |a: f32, b: f32| labels.iter().filter(|(t, _)| (a..b).contains(t)).all(|(_, m)| !*m);
        assert!(moving_in(0.7, 2.0) && still_in(2.7, 4.0) && moving_in(4.7, 6.0), "{labels:?}");
        assert!(resume.is_some_and(|v| v[1] > 0.3), "standing, it may go on the way it went: {resume:?}");
        let p = track.predicted(1.0);
        assert!((p[1] - track.position()[1] - 0.5).abs() < 0.15, "one second ahead: {p:?}");
        assert!(tr.update(1.0, &[Measurement::at([0.0, 0.0])]).is_empty(), "an older frame is ignored");
        let before = tr.tracks().to_vec();
        let last = 89.0f32 / 15.0;
        let again = tr.update(last as f64, &[Measurement::at(before[0].position()), Measurement::at([9.0, 9.0])]).to_vec();
        assert_eq!((again, tr.tracks()), (vec![1, 0], &before[..]), "the same instant again changes nothing");
    }

    #[test]
    fn a_stop_a_start_and_a_turn_are_followed_within_three_frames() {
        // 0.5 m/s along y, still from frame 30, off along x from frame 50, turning back
        // along y from frame 75; ±1 cm of noise. The constant-velocity filter alone
        // is still more than 0.15 m/s off 3 frames after them.
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        let velocity = |i: u32| match i {
            0..30 => [0.0, 0.5],
            30..50 => [0.0, 0.0],
            50..75 => [0.5, 0.0],
            _ => [0.0, -0.5],
        };
        let mut p = [2.0f32, -1.0];
        for i in 0..100u32 {
            if i > 0 {
                let v = velocity(i - 1);
                p = [p[0] + v[0] / 15.0, p[1] + v[1] / 15.0];
            }
            let m = Measurement::at([p[0] + rng.gen_range(-0.01..0.01), p[1] + rng.gen_range(-0.01..0.01)]);
            assert_eq!(tr.update(i as f64 / 15.0, &[m]), &[1], "frame {i}: one track throughout");
            let steps_ago = [30, 50, 75].iter().filter(|&&s| i >= s).map(|s| i - s).min();
            if i >= 10 && steps_ago.is_none_or(|a| a >= 3) {
                let (v, truth) = (tr.tracks()[0].velocity(), velocity(i));
                let err = (v[0] - truth[0]).hypot(v[1] - truth[1]);
                assert!(err < 0.15, "frame {i}: velocity {v:?}, truth {truth:?}");
            }
        }
    }

    #[test]
    fn a_walker_on_a_curve_is_followed_within_the_velocity_target() {
        // 0.6 m/s round a circle of 0.8 m, ±1 cm of noise, 20 walks: a turning
        // velocity is no step (the filter is not restarted on it), and the
        // plain filter's lag keeps its error under 0.15 m/s.
        let mut errors = Vec::new();
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut tr = Tracker::new(TrackerParams::default()).unwrap();
            let (r, w) = (0.8f32, 0.6 / 0.8);
            for i in 0..150 {
                let t = i as f32 / 15.0;
                let (s, c) = (w * t).sin_cos();
                tr.update(t as f64, &[Measurement::at([3.0 + r * c + rng.gen_range(-0.01..0.01), r * s + rng.gen_range(-0.01..0.01)])]);
                if i >= 15 {
                    let v = tr.tracks()[0].velocity();
                    errors.push((v[0] + r * w * s).hypot(v[1] - r * w * c));
                }
            }
        }
        errors.sort_by(f32::total_cmp);
        let p95 = errors[errors.len() * 95 / 100];
        assert!(p95 < 0.15, "velocity error p95 {p95}");
    }

    #[test]
    fn a_one_frame_ghost_never_becomes_a_track() {
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        tr.update(0.0, &at([1.0, 1.0]));
        tr.update(0.1, &[]);
        tr.update(0.2, &at([1.0, -1.0]));
        tr.update(0.3, &[]);
        assert!(tr.tracks().iter().all(|t| !t.confirmed));
        assert!(tr.tracks().is_empty(), "tentative tracks go at their first miss: {:?}", tr.tracks());
    }

    #[test]
    fn a_track_survives_a_short_occlusion_and_keeps_its_id() {
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        let pos = |t: f64| [1.0 + 0.5 * t as f32, 0.0];
        for i in 0..10 {
            tr.update(i as f64 * 0.1, &at(pos(i as f64 * 0.1)));
        }
        let id = tr.tracks()[0].id;
        for i in 10..16 {
            tr.update(i as f64 * 0.1, &[]); // 0.6 s unseen
        }
        tr.update(1.6, &at(pos(1.6)));
        assert_eq!(tr.tracks().len(), 1, "{:?}", tr.tracks());
        assert_eq!(tr.tracks()[0].id, id);
        for i in 17..40 {
            tr.update(i as f64 * 0.1, &[]);
        }
        assert!(tr.tracks().is_empty(), "dropped after max_unseen_s");
    }

    #[test]
    fn two_walkers_crossing_keep_their_ids() {
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut ids = None;
        for i in 0..60 {
            let t = i as f32 / 15.0;
            let a = [2.0, -1.2 + 0.6 * t];
            let b = [2.4, 1.2 - 0.6 * t];
            tr.update(t as f64, &[noisy(&mut rng, a), noisy(&mut rng, b)]);
            if i == 10 {
                let find = |y: f32| tr.tracks().iter().find(|k| k.confirmed && (k.position()[1] - y).abs() < 0.2).unwrap().id;
                ids = Some((find(a[1]), find(b[1])));
            }
        }
        let (ia, ib) = ids.unwrap();
        let get = |id: u64| tr.tracks().iter().find(|k| k.id == id).unwrap();
        assert!(get(ia).velocity()[1] > 0.4 && get(ib).velocity()[1] < -0.4, "{:?}", tr.tracks());
    }

    #[test]
    fn a_walker_measured_cut_then_whole_keeps_its_track_speed_and_label() {
        // Coming in from the side: measured cut (its centre guessed 0.1 m off,
        // towards the cut), then whole. The switch is a jump in the measured
        // centre, not motion.
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        for i in 0..40 {
            let t = i as f64 / 15.0;
            let truth = [2.0, -1.5 + 0.5 * t as f32];
            let cut = i < 20;
            let off = if cut { -0.1 } else { 0.0 };
            let xy = [truth[0] + rng.gen_range(-0.01..0.01), truth[1] + off + rng.gen_range(-0.01..0.01)];
            let ids = tr.update(t, &[Measurement { xy, radius_m: 0.25, cut }]).to_vec();
            assert_eq!(ids, vec![1], "frame {i}: one track throughout");
            let track = &tr.tracks()[0];
            if i >= 8 {
                let v = track.velocity();
                assert!(v[0].abs() < 0.1 && (v[1] - 0.5).abs() < 0.1, "frame {i}: velocity {v:?}");
                assert!(track.is_moving(), "frame {i}: {track:?}");
            }
        }
        let p = tr.tracks()[0].position();
        assert!((p[1] - (-1.5 + 0.5 * 39.0 / 15.0)).abs() < 0.05, "on the whole measurements now: {p:?}");
    }

    #[test]
    fn pieces_of_one_body_begin_one_track() {
        // A far body the clustering splits in two, from its first frame on: the second
        // piece lies inside the first's body and begins no track of its own.
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        for i in 0..10 {
            let y = 2.0 - 0.05 * i as f32;
            let ids = tr.update(i as f64 / 15.0, &[Measurement { xy: [4.1, y], radius_m: 0.2, cut: false }, Measurement { xy: [4.13, y + 0.02], radius_m: 0.15, cut: false }]).to_vec();
            let mut sorted = ids.clone();
            sorted.sort();
            assert_eq!(sorted, vec![0, 1], "frame {i}: one piece takes the track, the other none: {ids:?}");
        }
        assert_eq!(tr.tracks().len(), 1, "{:?}", tr.tracks());
        // Two bodies side by side are two tracks.
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        let ids = tr.update(0.0, &[Measurement { xy: [4.1, 2.0], radius_m: 0.2, cut: false }, Measurement { xy: [4.1, 2.5], radius_m: 0.2, cut: false }]).to_vec();
        assert_eq!(ids, vec![1, 2]);
    }

    #[test]
    fn the_f_quantile_is_the_tabulated_one() {
        // F(2, d) upper quantiles from the tables: (d, confidence, value).
        for (d, c, f) in [(4, 0.95, 6.944), (10, 0.99, 7.559), (6, 0.99, 10.925), (20, 0.95, 3.493)] {
            assert!((f_critical_2(d, c) - f).abs() < 2e-3, "F(2, {d}) at {c}: {}", f_critical_2(d, c));
        }
    }

    #[test]
    fn a_slow_walker_is_labelled_moving_within_five_frames_and_a_jittering_box_never() {
        // 0.3 m/s: below what a filter whose velocity is 0.19 m/s uncertain
        // (the motion model's allowance) could call moving at twice that.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        let mut first_moving = None;
        for i in 0..30 {
            let t = i as f64 / 15.0;
            let walker = [2.0, -0.5 + 0.3 * t as f32];
            let m = Measurement::at([walker[0] + rng.gen_range(-0.005..0.005), walker[1] + rng.gen_range(-0.005..0.005)]);
            tr.update(t, &[m]);
            if tr.tracks()[0].is_moving() && first_moving.is_none() {
                first_moving = Some(tr.tracks()[0].frames);
            }
        }
        assert!(first_moving.is_some_and(|f| f <= 5), "labelled moving at frame {first_moving:?}");
        let mut tr = Tracker::new(TrackerParams::default()).unwrap();
        for i in 0..150 {
            // ±2 cm of jitter each frame, and a slow 1 cm/s creep (a centre settling as more is seen).
            let t = i as f64 / 15.0;
            tr.update(t, &[Measurement::at([3.0 + 0.01 * t as f32 + rng.gen_range(-0.02..0.02), 1.0 + rng.gen_range(-0.02..0.02)])]);
            assert!(!tr.tracks()[0].is_moving(), "frame {i}: {:?}", tr.tracks()[0]);
        }
    }

    #[test]
    fn bad_parameters_are_named() {
        let cases: [(fn(&mut TrackerParams), &str); 8] = [
            (|p| p.manoeuvre_confidence = 0.0, "tracker.manoeuvre_confidence"),
            (|p| p.gate_chi2 = 0.0, "tracker.gate_chi2"),
            (|p| p.moving_confidence = 1.0, "tracker.moving_confidence"),
            (|p| p.label_window_s = 0.0, "tracker.label_window_s"),
            (|p| p.max_depth_spread_ratio = -1.0, "tracker.max_depth_spread_ratio"),
            (|p| p.cut_radius_m = f32::INFINITY, "tracker.cut_radius_m"),
            (|p| p.confirm_hits = 6, "tracker.confirm_hits"),
            (|p| p.measurement_sigma_m = f32::NAN, "tracker.measurement_sigma_m"),
        ];
        for (edit, name) in cases {
            let mut p = TrackerParams::default();
            edit(&mut p);
            assert_eq!(Tracker::new(p).unwrap_err().name, name);
        }
    }
}
