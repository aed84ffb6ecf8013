//! The ground set against the simulator's per-pixel truth (`ground-station
//! eval`'s library, at 424×240 to keep CI light): zone-wise ground beside the
//! paper's single RANSAC plane on the very same frames. The frames are
//! deterministic (seeded noise, scripted drive), so each score is the same on
//! every run; the bounds below are the ground issue's requirements.

use ground_station::eval::{eval_world, EvalOptions, Scores};
use rover_sim::world::World;

fn eval(name: &str) -> (Scores, Scores) {
    let opts = EvalOptions { width: 424, height: 240, max_frames: 90, ..EvalOptions::default() };
    let mut s = eval_world(&World::bundled(name).unwrap(), &opts, None, &mut || {}).unwrap();
    assert_eq!(s.len(), 2);
    let plane = s.pop().unwrap();
    let zones = s.pop().unwrap();
    assert_eq!((zones.method.as_str(), plane.method.as_str()), ("zones", "plane"));
    eprintln!(
        "{name:14} ground F1 zones {:.3} plane {:.3}; false-obstacle frames zones {}/{} plane {}/{}; obstacles found {}/{}",
        zones.ground.f1(),
        plane.ground.f1(),
        zones.false_obstacle_frames,
        zones.frames,
        plane.false_obstacle_frames,
        plane.frames,
        zones.obstacles_found,
        zones.obstacles_visible
    );
    (zones, plane)
}

/// Ramps, hills and bumps within the rover's climb are ground: no frame with a
/// false obstacle on the way (≤ 1 %), where the single plane sees one in many.
#[test]
fn climbable_slopes_are_ground() {
    let mut plane_false = 0;
    for name in ["hill", "ramp_up_10", "ramp_up_20", "ramp_down_10", "ramp_down_20", "rolling_hills", "bumps"] {
        let (z, p) = eval(name);
        assert!(z.frames >= 60, "{name}: {z:?}");
        assert!(z.false_obstacle_rate() <= 0.01, "{name}: {} of {} frames with a false obstacle", z.false_obstacle_frames, z.frames);
        assert!(z.ground.f1() >= p.ground.f1(), "{name}: ground F1 {} below the plane's {}", z.ground.f1(), p.ground.f1());
        plane_false += p.false_obstacle_frames;
    }
    assert!(plane_false > 50, "the baseline's failure is real: {plane_false} false-obstacle frames");
}

/// Obstacles at least 10 cm tall within 3 m are found, the low box included.
#[test]
fn obstacles_of_10_cm_within_3_m_are_found() {
    for name in ["low_box", "indoor_three", "kerb"] {
        let (z, _) = eval(name);
        assert!(z.obstacles_visible > 20, "{name}: {z:?}");
        assert!(z.obstacle_recall() >= 0.99, "{name}: found {} of {}", z.obstacles_found, z.obstacles_visible);
    }
}

/// Every ditch and drop-off is seen below the ground before the rover is
/// within its stopping distance.
#[test]
fn ditches_and_drop_offs_are_seen_in_time() {
    for name in ["ditch", "drop_off", "drop_off_round"] {
        let (z, _) = eval(name);
        assert!(!z.hazards.is_empty(), "{name}");
        for h in &z.hazards {
            assert!(h.in_time, "{name}: hole {} first seen at {:?} m, stopping takes {} m", h.hole, h.first_detected_m, h.stopping_distance_m);
        }
    }
}
