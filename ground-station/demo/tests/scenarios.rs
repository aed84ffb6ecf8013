//! Closed-loop scenarios: the station and a simulated rover over real QUIC on
//! loopback (pairing, mutual TLS, the agent library with the sim camera and
//! sim drive), in every bundled course. 424×240 keeps CI light; the sim runs
//! lock-step, so each outcome is the same on every run and machine.

use rover_demo::{run_demo, DemoOptions, DemoReport};
use rover_sim::world::World;

fn run(name: &str) -> DemoReport {
    run_with(name, |_| {})
}

fn run_with(name: &str, tweak: impl FnOnce(&mut DemoOptions)) -> DemoReport {
    let world = World::bundled(name).unwrap();
    let mut opts = DemoOptions { width: 424, height: 240, duration_s: 90.0, ..DemoOptions::new(world) };
    tweak(&mut opts);
    let r = run_demo(&opts, None).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    eprintln!(
        "scenario {:13} end {:8} goal {:5} time_to_goal_s {:>6} min_clearance_m {:.3} collisions {} fell {} frames {} holds {} latency p50 {:.1} ms p99 {:.1} ms",
        r.world,
        r.end,
        r.reached_goal,
        r.time_to_goal_s.map(|t| format!("{t:.2}")).unwrap_or("-".into()),
        r.min_clearance_m,
        r.collisions,
        r.fell,
        r.frames,
        r.lockstep_holds,
        r.latency_ms.p50,
        r.latency_ms.p99
    );
    r
}

/// Checks a run against what its world promises: reach the goal, or stop safely short of it.
fn check(name: &str) -> DemoReport {
    let reachable = World::bundled(name).unwrap().reachable;
    let r = run(name);
    assert_eq!(r.collisions, 0, "{name}: collided: {r:?}");
    assert!(!r.fell, "{name}: fell: {r:?}");
    assert!(r.frames > 20, "{name}: the loop barely ran: {r:?}");
    if reachable {
        assert!(r.reached_goal, "{name}: goal not reached: {r:?}");
        assert_eq!(r.end, "goal");
    } else {
        assert!(!r.reached_goal, "{name}: reached an unreachable goal?! {r:?}");
        assert_eq!(r.end, "stopped", "{name}: expected a safe stop: {r:?}");
    }
    r
}

#[test]
fn indoor_three_obstacles() {
    check("indoor_three");
}

#[test]
fn clutter() {
    check("clutter");
}

#[test]
fn narrow_gap() {
    let r = check("narrow_gap");
    // The gap leaves 0.15 m each side: passing it at all means clearance stayed under that.
    assert!(r.min_clearance_m <= 0.15 + 1e-3, "{r:?}");
}

#[test]
fn dead_end_stops_safely() {
    let r = check("dead_end");
    assert_eq!(r.last_reason.as_deref(), Some("Blocked"), "{r:?}");
}

#[test]
fn moving_obstacle_crossing() {
    check("crossing");
}

#[test]
fn drop_off_stops_before_the_edge() {
    let r = check("drop_off");
    assert_eq!(r.last_reason.as_deref(), Some("NoGround"), "{r:?}");
    assert!(r.final_pose[0] < 3.0 - 0.2, "front of the footprint is short of the ledge at x = 3: {r:?}");
}

#[test]
fn same_seed_same_outcome_whatever_the_link_timing() {
    let a = run("crossing");
    // The camera gives up waiting for each command after 3 ms and re-sends the
    // instant: many frames are repeated, sim time is held, the outcome must not change.
    let b = run_with("crossing", |o| o.lockstep_wait_ms = 3);
    assert!(b.lockstep_holds > a.lockstep_holds + 20, "the timing really differed: {} vs {} holds", a.lockstep_holds, b.lockstep_holds);
    // Everything the simulation decides must match; wall-clock measures (fps,
    // latency, how many frames flowed before the run was seen to end) may differ.
    assert_eq!(
        (a.collisions, a.reached_goal, a.time_to_goal_s, a.min_clearance_m, a.final_pose, &a.end, a.distance_m),
        (b.collisions, b.reached_goal, b.time_to_goal_s, b.min_clearance_m, b.final_pose, &b.end, b.distance_m),
    );
}

/// The paper's limitation was that one RANSAC plane cannot model a hill; the
/// zone-wise ground takes it as ground, and the rover drives over it.
#[test]
fn hill_is_ground_and_driven_over() {
    check("hill");
}

// The ground set: slopes within the rover's climb are ground, kerbs, ditches and
// ledges are driven round, and a low box is an obstacle.

#[test]
fn ramp_up_10() {
    check("ramp_up_10");
}

#[test]
fn ramp_up_20() {
    check("ramp_up_20");
}

#[test]
fn ramp_down_10() {
    check("ramp_down_10");
}

#[test]
fn ramp_down_20() {
    check("ramp_down_20");
}

#[test]
fn rolling_hills() {
    check("rolling_hills");
}

#[test]
fn bumps_pitch_and_roll_the_camera() {
    check("bumps");
}

#[test]
fn kerb_is_driven_round() {
    check("kerb");
}

#[test]
fn ditch_is_driven_round() {
    check("ditch");
}

#[test]
fn drop_off_is_driven_round_on_the_high_side() {
    check("drop_off_round");
}

#[test]
fn low_box_is_an_obstacle() {
    check("low_box");
}

// Moving obstacles (#12): tracked, their paths predicted; escape is possible in each.

#[test]
fn pedestrian_walking_head_on() {
    check("pedestrian_head_on");
}

#[test]
fn two_pedestrians_crossing_the_way() {
    // The near one comes in from the side too close ever to be wholly in view: tracked from its inner edge.
    check("pedestrians_crossing");
}

#[test]
fn pedestrian_overtaking_from_behind() {
    check("overtaking");
}

#[test]
fn moving_box_beside_still_clutter() {
    check("moving_box_clutter");
}

#[test]
fn box_that_stops_on_the_path_and_starts_again() {
    check("stop_and_start");
}
