//! Obstacle tracking against the simulator's truth (`ground-station eval`'s
//! library, zone-wise ground, at 424×240 to keep CI light). The frames are
//! deterministic (seeded noise, scripted drive), so each score is the same on
//! every run. The bounds are the moving-obstacle issue's targets (labels
//! ≥ 95 % right, velocity p95 ≤ 0.15 m/s) where this build meets them (README,
//! Moving obstacles, has every world's scores).

use ground_station::eval::{eval_world, EvalOptions, TrackingScores};
use ground_station::pipeline::GroundMethod;
use rover_sim::world::World;

fn track(name: &str) -> TrackingScores {
    track_frames(name, 90)
}

fn track_frames(name: &str, frames: usize) -> TrackingScores {
    let opts = EvalOptions { width: 424, height: 240, max_frames: frames, methods: vec![GroundMethod::Zones], ..EvalOptions::default() };
    let s = eval_world(&World::bundled(name).unwrap(), &opts, None, &mut || {}).unwrap();
    let t = s[0].tracking.clone();
    eprintln!(
        "{name:20} velocity error mean {:.3} p95 {:.3} m/s ({} samples); labels {}/{}, moving {}/{}; id switches {}; false tracks {}",
        t.velocity_error_mean_mps,
        t.velocity_error_p95_mps,
        t.velocity_samples,
        t.labels_correct,
        t.labels_scored,
        t.moving_labels_correct,
        t.moving_labels_scored,
        t.id_switches,
        t.false_tracks
    );
    t
}

/// A pedestrian walking at the rover is tracked as one moving obstacle with its velocity.
#[test]
fn a_pedestrian_walking_head_on_is_tracked_moving() {
    let t = track("pedestrian_head_on");
    assert!(t.moving_labels_scored >= 40, "{t:?}");
    assert!(t.moving_labels_correct as f64 >= 0.95 * t.moving_labels_scored as f64, "{t:?}");
    assert!(t.velocity_error_mean_mps <= 0.1 && t.velocity_error_p95_mps <= 0.15, "{t:?}");
    assert_eq!(t.id_switches, 0, "{t:?}");
}

/// Two pedestrians crossing in opposite directions, one passing behind the
/// other: both tracked moving, with their velocities, no id taken over and
/// no track that is nobody (a half-hidden body is not measured).
#[test]
fn two_pedestrians_crossing_are_told_apart() {
    let t = track("pedestrians_crossing");
    assert!(t.moving_labels_scored >= 30, "{t:?}");
    assert!(t.label_accuracy() >= 0.95, "{t:?}");
    assert!(t.velocity_error_p95_mps <= 0.15, "{t:?}");
    assert_eq!((t.id_switches, t.false_tracks), (0, 0), "{t:?}");
}

/// A box crossing among still boxes and poles: it is moving, they are not.
#[test]
fn a_moving_box_among_still_ones_is_told_apart() {
    let t = track("moving_box_clutter");
    assert!(t.moving_labels_scored >= 40 && t.labels_scored > t.moving_labels_scored, "both kinds were scored: {t:?}");
    assert!(t.label_accuracy() >= 0.95, "{t:?}");
    assert!(t.velocity_error_mean_mps <= 0.1 && t.velocity_error_p95_mps <= 0.15, "{t:?}");
    assert_eq!((t.id_switches, t.false_tracks), (0, 0), "{t:?}");
}

/// A box that stops on the rover's path and sets off again, and a pedestrian
/// who overtakes the rover and turns ahead of it: the steps in velocity are
/// followed within a few frames (the filter restarts at them), not 5 or 6
/// frames late.
#[test]
fn stops_starts_and_turns_are_followed() {
    for name in ["stop_and_start", "overtaking"] {
        let t = track_frames(name, 150);
        assert!(t.moving_labels_scored >= 60, "{name}: {t:?}");
        assert!(t.label_accuracy() >= 0.95, "{name}: {t:?}");
        assert!(t.velocity_error_p95_mps <= 0.15, "{name}: {t:?}");
        assert_eq!((t.id_switches, t.false_tracks), (0, 0), "{name}: {t:?}");
    }
}

/// In a world where nothing moves, nothing is labelled moving.
#[test]
fn still_obstacles_stay_still() {
    let t = track("indoor_three");
    assert!(t.labels_scored >= 40, "{t:?}");
    assert_eq!(t.labels_correct, t.labels_scored, "{t:?}");
    assert!(t.velocity_error_p95_mps <= 0.1, "{t:?}");
    assert_eq!(t.false_tracks, 0, "{t:?}");
}
