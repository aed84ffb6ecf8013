//! Manoeuvre detection: has a track's velocity changed in a step (a stop, a
//! start, a turn)? A constant-velocity Kalman filter follows such a step only
//! as fast as its motion noise lets it, 5 or 6 frames behind; noise loose
//! enough to follow at once would make every steady walk jitter.
//!
//! The test compares two models of the positions measured since the last
//! change: one straight line, and a broken line (two straight segments joined
//! at a knot, the position continuous across it, as a velocity step leaves
//! it). The knot is taken where the broken line fits best, and the change is
//! significant when an F-test says so at the given confidence, shared out
//! over the knots tried (Bonferroni). As in the tracker's moving label, the
//! noise is the fit's own scatter, so no noise level is assumed. This is the
//! sliding-window form of the generalized likelihood ratio test for a jump in
//! a state (Willsky and Jones, IEEE TAC 1976), with an unknown noise level.
//!
//! A step in the measured position (the centre's estimate moving as the
//! view of a body changes) is told apart from a step in velocity: a line with
//! a jump in it competes with the broken line, and where it fits best the
//! step is one of position, the velocity staying. A parabola competes too: a
//! walker on a curve, whose velocity turns steadily, makes no step.

use nalgebra::{Matrix3, Vector3};

/// The fewest positions tested: the broken line has 3 parameters an axis, and
/// the F-test needs scatter round it.
pub const MIN_POSITIONS: usize = 7;

/// What stepped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// The body's velocity (a stop, a start, a turn).
    Velocity,
    /// The measured position, the velocity staying: the centre's estimate
    /// moved as the view of the body changed, the body did not.
    Position,
}

/// A significant step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Change {
    pub step: Step,
    /// Index of the knot in the positions tested: the first position of the new motion or measurement.
    pub knot: usize,
    /// The fit at the last position's time (m), and its slope after the knot (m/s).
    pub position: [f32; 2],
    pub velocity: [f32; 2],
    /// The jump in the measured position (m; zero for a step in velocity).
    pub jump: [f32; 2],
    /// Per axis, the covariance of (position, velocity) for a measurement
    /// variance of 1 (scale it by the measurement's variance):
    /// `[var position, covariance, var velocity]`.
    pub unit_covariance: [f64; 3],
    /// The measurements' variance (m², per coordinate) as the fit's scatter shows it.
    pub scatter_m2: f64,
}

impl Change {
    /// The velocity after the step differs from `velocity` beyond what the
    /// fit's own scatter explains, at χ² (2 degrees of freedom) `chi2`.
    pub fn contradicts(&self, velocity: [f32; 2], chi2: f32) -> bool {
        let var = self.scatter_m2 * self.unit_covariance[2];
        let d2 = (0..2).map(|a| ((self.velocity[a] - velocity[a]) as f64).powi(2)).sum::<f64>();
        d2 > chi2 as f64 * var
    }
}

/// Tests timed positions (oldest first, the same body measured the same way)
/// for a step; `confidence` is that of each test, all knots together. None
/// with fewer than [`MIN_POSITIONS`], or when one straight line explains them.
///
/// The step must show with at least two positions after the knot, and also
/// without the last position: one wild measurement is not a step, whether it
/// is the last (the test without it finds nothing) or the one before (two
/// positions after the knot that disagree are no new line).
pub fn detect(positions: &[(f64, [f32; 2])], confidence: f32) -> Option<Change> {
    let n = positions.len();
    if n < MIN_POSITIONS {
        return None;
    }
    // Relative to the last position, for precision.
    let (t_last, p_last) = positions[n - 1];
    let pts: Vec<(f64, [f64; 2])> = positions.iter().map(|(t, p)| (t - t_last, [(p[0] - p_last[0]) as f64, (p[1] - p_last[1]) as f64])).collect();
    let line_rss = |k: usize| super::line_fit(&positions[..k]).map(|(_, rss, _)| rss);
    // Without the last position, one position after the knot cannot tell a bend from a jump.
    significant_knot(&pts[..n - 1], line_rss(n - 1)?, 1, confidence)?;
    let fit = significant_knot(&pts, line_rss(n)?, 2, confidence)?;
    // At the last position's time, `tau` after the knot, the position is
    // c·β and the velocity e·β (see [`knotted_line`] for the parameters).
    let tau = -pts[fit.knot].0;
    let (c, e) = match fit.step {
        Step::Velocity => (Vector3::new(1.0, 0.0, tau), Vector3::new(0.0, 0.0, 1.0)),
        Step::Position => (Vector3::new(1.0, tau, 1.0), Vector3::new(0.0, 1.0, 0.0)),
    };
    let (mc, me) = (fit.m * c, fit.m * e);
    Some(Change {
        step: fit.step,
        knot: fit.knot,
        position: [0, 1].map(|a| (c.dot(&fit.beta[a]) + p_last[a] as f64) as f32),
        velocity: [0, 1].map(|a| e.dot(&fit.beta[a]) as f32),
        jump: [0, 1].map(|a| if fit.step == Step::Position { fit.beta[a][2] as f32 } else { 0.0 }),
        unit_covariance: [c.dot(&mc), c.dot(&me), e.dot(&me)],
        scatter_m2: fit.scatter_m2,
    })
}

/// A line with a knot, fitted.
struct KnotFit {
    step: Step,
    knot: usize,
    /// The inverse of the normal matrix (the same for both axes), the parameters an axis.
    m: Matrix3<f64>,
    beta: [Vector3<f64>; 2],
    scatter_m2: f64,
}

/// The knot (with at least `after` positions after it) where a line with a
/// bend or a jump fits best, if it fits better than a parabola (a constant
/// acceleration: a walker on a curve is no step) and significantly better
/// than one straight line (whose residual sum of squares is `rss_line`).
fn significant_knot(pts: &[(f64, [f64; 2])], rss_line: f64, after: usize, confidence: f32) -> Option<KnotFit> {
    let n = pts.len();
    if n < 6 || n < after + 2 {
        return None;
    }
    let rss_curve = parabola_rss(pts);
    // A jump's knot is the first position after it, a bend's the last before:
    // as many positions after either.
    let bends = (1..n - after).map(|k| (Step::Velocity, k));
    let jumps = (2..=n - after).map(|k| (Step::Position, k));
    let tried = 2 * (n - after - 1);
    let (rss, step, knot, m, beta) = bends
        .chain(jumps)
        .filter_map(|(step, k)| knotted_line(pts, k, step).map(|(rss, m, beta)| (rss, step, k, m, beta)))
        .min_by(|a, b| a.0.total_cmp(&b.0))?;
    if rss_curve.is_some_and(|c| c <= rss) {
        return None;
    }
    let dof = 2 * n - 6;
    // A floor of 1 mm² per coordinate under the scatter, as in the label's
    // test: positions exactly on two lines (a simulator without noise) must
    // not make a millimetre's wobble significant.
    let scatter_m2 = (rss / dof as f64).max(1e-6);
    let f = ((rss_line - rss).max(0.0) / 2.0) / scatter_m2;
    let alpha = (1.0 - confidence as f64) / tried as f64;
    (f > super::f_critical_2(dof, (1.0 - alpha) as f32) as f64).then_some(KnotFit { step, knot, m, beta, scatter_m2 })
}

/// The residual sum of squares (both axes) of the least-squares parabola in
/// time (a constant acceleration: a walker on a curve).
fn parabola_rss(pts: &[(f64, [f64; 2])]) -> Option<f64> {
    let tm = pts.iter().map(|(t, _)| t).sum::<f64>() / pts.len() as f64;
    let row = |t: f64| Vector3::new(1.0, t - tm, (t - tm) * (t - tm));
    least_squares(pts, row).map(|(rss, _, _)| rss)
}

/// The least-squares line with a knot at position `knot`'s time: its
/// residual sum of squares (both axes), the inverse of its normal matrix (the
/// same for both axes) and its parameters an axis. Those are, for a step in
/// velocity (a bend), the position at the knot, the slope before and the
/// slope after; for a step in position (a jump), the position at the knot
/// before the jump, the slope and the jump.
fn knotted_line(pts: &[(f64, [f64; 2])], knot: usize, step: Step) -> Option<(f64, Matrix3<f64>, [Vector3<f64>; 2])> {
    let tk = pts[knot].0;
    least_squares(pts, |t| match step {
        Step::Velocity => Vector3::new(1.0, (t - tk).min(0.0), (t - tk).max(0.0)),
        Step::Position => Vector3::new(1.0, t - tk, if t >= tk { 1.0 } else { 0.0 }),
    })
}

/// The least-squares fit, both axes, of a model with three parameters an
/// axis whose regressors at time t are `row(t)`: its residual sum of squares,
/// the inverse of its normal matrix and its parameters an axis.
fn least_squares(pts: &[(f64, [f64; 2])], row: impl Fn(f64) -> Vector3<f64>) -> Option<(f64, Matrix3<f64>, [Vector3<f64>; 2])> {
    let mut g = Matrix3::zeros();
    let mut b = [Vector3::zeros(); 2];
    for (t, p) in pts {
        let x = row(*t);
        g += x * x.transpose();
        for a in 0..2 {
            b[a] += x * p[a];
        }
    }
    let m = g.try_inverse()?;
    let beta = [m * b[0], m * b[1]];
    let rss = pts.iter().map(|(t, p)| (0..2).map(|a| (p[a] - row(*t).dot(&beta[a])).powi(2)).sum::<f64>()).sum();
    Some((rss, m, beta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Positions at 15 fps of a body going at `v1` until `t_change`, then at `v2`, with uniform noise of ±`noise`.
    fn walk(frames: usize, t_change: f64, v1: [f64; 2], v2: [f64; 2], noise: f32, seed: u64) -> Vec<(f64, [f32; 2])> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..frames)
            .map(|i| {
                let t = i as f64 / 15.0;
                let (a, b) = (t.min(t_change), (t - t_change).max(0.0));
                let p = [0, 1].map(|k| (1.0 + v1[k] * a + v2[k] * b) as f32 + rng.gen_range(-noise..=noise));
                (t, p)
            })
            .collect()
    }

    #[test]
    fn a_stop_is_found_two_frames_after_with_the_new_velocity() {
        // 0.4 m/s, stopping at frame 20: two still positions after the stop.
        let pts = walk(23, 20.0 / 15.0, [0.0, 0.4], [0.0, 0.0], 0.005, 1);
        let c = detect(&pts, 0.999).expect("a stop two frames ago");
        assert_eq!((c.step, c.knot), (Step::Velocity, 20));
        assert!(c.velocity[0].hypot(c.velocity[1]) < 0.1, "{c:?}");
        let truth = 1.0 + 0.4 * 20.0 / 15.0;
        assert!((c.position[1] - truth).abs() < 0.02 && (c.position[0] - 1.0).abs() < 0.02, "{c:?}");
        assert!(c.unit_covariance.iter().all(|v| v.is_finite()) && c.unit_covariance[0] > 0.0 && c.unit_covariance[2] > 0.0);
        // One frame after, the new motion is a single position: never a change.
        assert_eq!(detect(&pts[..22], 0.999), None);
    }

    #[test]
    fn a_turn_is_found_and_the_slope_after_it_is_the_new_heading() {
        let pts = walk(30, 20.0 / 15.0, [0.9, 0.0], [0.79, 0.43], 0.005, 2);
        let c = detect(&pts, 0.999).expect("a turn ten frames ago");
        assert!((19..=21).contains(&c.knot), "{c:?}");
        assert!((c.velocity[0] - 0.79).abs() < 0.05 && (c.velocity[1] - 0.43).abs() < 0.05, "{c:?}");
    }

    #[test]
    fn steady_motion_and_standing_are_no_change_at_any_noise() {
        // Over many noisy walks, false changes stay near the test's 0.1 %.
        let mut false_changes = 0;
        for seed in 0..400 {
            for noise in [0.0, 0.002, 0.02, 0.05] {
                let v = [0.6 * (seed % 3) as f64, -0.3];
                let pts = walk(32, 99.0, v, v, noise, seed);
                false_changes += detect(&pts, 0.999).is_some() as u32;
            }
        }
        assert!(false_changes <= 4, "{false_changes} false changes in 1600 walks");
    }

    #[test]
    fn a_walker_on_a_curve_makes_no_step() {
        // 0.8 m/s round a circle of 1.5 m: the velocity turns a radian in the 2 s tested.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let (r, w) = (1.5f64, 0.8 / 1.5);
        let pts: Vec<(f64, [f32; 2])> = (0..32)
            .map(|i| {
                let t = i as f64 / 15.0;
                (t, [(r * (w * t).cos()) as f32 + rng.gen_range(-0.005..0.005), (r * (w * t).sin()) as f32 + rng.gen_range(-0.005..0.005)])
            })
            .collect();
        assert_eq!(detect(&pts, 0.999), None);
    }

    #[test]
    fn a_single_wild_position_is_no_change() {
        // 8 times the noise, on the last position or the one before.
        for wild in [19, 18] {
            let mut pts = walk(20, 99.0, [0.5, 0.0], [0.5, 0.0], 0.005, 3);
            pts[wild].1[1] += 0.04;
            assert_eq!(detect(&pts, 0.999), None, "wild position {wild}");
        }
    }

    #[test]
    fn a_jump_in_the_measured_position_is_told_from_a_step_in_velocity() {
        // The centre's estimate moves 4 cm at frame 18 (the view of the body changed), the body does not.
        let mut pts = walk(21, 99.0, [0.0, 0.4], [0.0, 0.4], 0.002, 6);
        for p in &mut pts[18..] {
            p.1[0] -= 0.04;
        }
        let c = detect(&pts, 0.999).expect("a step in position");
        assert_eq!((c.step, c.knot), (Step::Position, 18));
        assert!((c.jump[0] + 0.04).abs() < 0.005 && c.jump[1].abs() < 0.005, "{c:?}");
        assert!(c.velocity[0].abs() < 0.02 && (c.velocity[1] - 0.4).abs() < 0.02, "the velocity stays: {c:?}");
        let c = detect(&walk(21, 18.0 / 15.0, [0.0, 0.4], [-0.3, 0.4], 0.002, 6), 0.999).expect("a step in velocity");
        assert_eq!(c.step, Step::Velocity);
        assert!(c.contradicts([0.0, 0.4], 9.21) && !c.contradicts([-0.3, 0.4], 9.21), "{c:?}");
    }

    #[test]
    fn too_few_or_simultaneous_positions_are_no_change() {
        let pts = walk(5, 2.0 / 15.0, [0.5, 0.0], [-0.5, 0.0], 0.0, 4);
        assert_eq!(detect(&pts, 0.999), None);
        assert_eq!(detect(&[(1.0, [0.0, 0.0]); 8], 0.999), None);
    }
}
