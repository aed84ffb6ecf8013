//! Behaviour tests of the planner, through [`Planner::plan`].

use super::*;

/// A ground grid like a camera sees it: points every 2 cm over x in 0.3..`to_x`, |y| < 2.
fn ground(to_x: f32) -> Vec<[f32; 3]> {
    let mut v = Vec::new();
    let mut x = 0.3;
    while x < to_x {
        let mut y = -2.0;
        while y < 2.0 {
            v.push([x, y, 0.0]);
            y += 0.02;
        }
        x += 0.02;
    }
    v
}

/// A box of obstacle points (surface sampled every 2 cm) and, as a camera would,
/// with the ground behind it removed.
fn block(x0: f32, x1: f32, y0: f32, y1: f32) -> Vec<[f32; 3]> {
    let mut v = Vec::new();
    let mut x = x0;
    while x <= x1 {
        let mut y = y0;
        while y <= y1 {
            for z in [0.1, 0.2, 0.3] {
                v.push([x, y, z]);
            }
            y += 0.02;
        }
        x += 0.02;
    }
    v
}

fn plan(pl: &mut Planner, obstacles: &[[f32; 3]], cloud: &[[f32; 3]], pose: Option<Pose2D>) -> Plan {
    pl.plan(&PlanInput { obstacle_points: obstacles, hazard_points: &[], cloud, ground: &GroundSurface::Plane([0.0, 0.0, 1.0, 0.0]), pose, latency_s: 0.1, moving: &[] })
}

fn planner() -> Planner {
    Planner::new(PlannerParams::default()).unwrap()
}

#[test]
fn open_ground_drives_straight_at_full_speed() {
    let mut pl = planner();
    let g = ground(3.0);
    let out = plan(&mut pl, &[], &g, None);
    assert_eq!(out.reason, SteerReason::Clear);
    assert!((out.twist.linear_mps - 0.5).abs() < 1e-6, "{out:?}");
    assert!(out.twist.angular_radps.abs() < 1e-6);
}

#[test]
fn obstacle_ahead_steers_around_it() {
    let mut pl = planner();
    let g = ground(3.0);
    // A box 1.2 m ahead, offset to the right: the rover should go left.
    let obs = block(1.2, 1.5, -0.5, 0.1);
    let out = plan(&mut pl, &obs, &g, None);
    assert_eq!(out.reason, SteerReason::Obstacle);
    assert!(out.twist.angular_radps > 0.0, "turns left, away from the box: {out:?}");
    let th = out.heading_rad.unwrap();
    // Check the chosen corridor really misses the box.
    let hw = 0.25;
    for q in &obs {
        let lateral = -q[0] * th.sin() + q[1] * th.cos();
        assert!(lateral.abs() > hw, "corridor at {th} touches {q:?}");
    }
}

#[test]
fn speed_obeys_the_stopping_formula() {
    let mut pl = planner();
    let a = pl.params().decel_mps2;
    // v·L + v²/2a = d for the speed returned.
    for (d, l) in [(0.5f32, 0.1f32), (1.0, 0.3), (0.05, 0.0)] {
        let v = pl.safe_speed(d, l);
        let lt = l + pl.params().reaction_s;
        assert!((v * lt + v * v / (2.0 * a) - d).abs() < 1e-4, "d={d} l={l} v={v}");
    }
    assert_eq!(pl.safe_speed(-1.0, 0.1), 0.0);
    assert!(pl.safe_speed(1.0, 0.5) < pl.safe_speed(1.0, 0.05), "more latency, slower");
    // A wall across the way 0.6 m ahead of the front: speed limited accordingly.
    let g = ground(3.0);
    let wall = block(0.8, 0.85, -2.0, 2.0);
    let out = plan(&mut pl, &wall, &g, None);
    let clear = 0.8 - 0.2;
    assert!(out.twist.linear_mps <= pl.safe_speed(clear - pl.params().brake_buffer_m, 0.1) + 1e-4, "{out:?}");
    assert!(out.twist.linear_mps > 0.0);
}

#[test]
fn boxed_in_turns_in_place_then_gives_up() {
    // The same view at every heading (not a real room): no memory, or it would remember a ring of walls.
    let mut pl = Planner::new(PlannerParams { memory_m: 0.0, ..Default::default() }).unwrap();
    let g = ground(3.0);
    // 0.15 m from the front (< stop distance), but outside the turning circle.
    let wall = block(0.35, 0.4, -2.0, 2.0);
    let mut yaw = 0.0f32;
    let first = plan(&mut pl, &wall, &g, Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: yaw }));
    assert_eq!(first.reason, SteerReason::Blocked);
    assert_eq!(first.twist.linear_mps, 0.0);
    assert!(first.twist.angular_radps != 0.0);
    let dir = first.twist.angular_radps.signum();
    // The same view after every turn step (a closed box): keeps the same direction, then stops.
    let mut stopped = false;
    for _ in 0..200 {
        yaw = wrap(yaw + dir * 0.1);
        let out = plan(&mut pl, &wall, &g, Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: yaw }));
        assert_eq!(out.reason, SteerReason::Blocked);
        if out.twist == Twist::STOP {
            stopped = true;
            break;
        }
        assert_eq!(out.twist.angular_radps.signum(), dir, "turn direction is sticky");
    }
    assert!(stopped, "gives up after a full turn");
    // A way opens: it drives again.
    let out = plan(&mut pl, &[], &g, Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: yaw }));
    assert!(out.twist.linear_mps > 0.0, "{out:?}");
}

#[test]
fn obstacle_inside_the_turning_circle_means_stop_not_turn() {
    let mut pl = planner();
    let g = ground(3.0);
    let mut obs = block(0.35, 0.4, -2.0, 2.0);
    obs.extend(block(0.2, 0.25, 0.2, 0.25)); // right at the front-left corner
    let out = plan(&mut pl, &obs, &g, None);
    assert_eq!((out.reason, out.twist), (SteerReason::Blocked, Twist::STOP));
}

#[test]
fn no_ground_ahead_stops() {
    let mut pl = planner();
    // The ground ends 0.45 m ahead (a ledge, already in the blind zone): nothing beyond it.
    let g = ground(0.45);
    let out = plan(&mut pl, &[], &g, None);
    assert_eq!((out.reason, out.twist), (SteerReason::NoGround, Twist::STOP), "{out:?}");
    // Ground ending a little further away only slows the rover.
    let g = ground(0.55);
    let far = plan(&mut planner(), &[], &g, None);
    assert!(far.twist.linear_mps > 0.0 && far.twist.linear_mps < 0.5, "{far:?}");
}

#[test]
fn a_plane_far_below_is_not_the_ground() {
    // RANSAC locked onto the floor 1 m below a ledge: the ground ahead must still count as missing.
    let mut pl = planner();
    let mut cloud = ground(0.45);
    cloud.extend(ground(3.0).into_iter().filter(|q| q[0] > 1.0).map(|q| [q[0], q[1], -1.0]));
    let out = pl.plan(&PlanInput {
        obstacle_points: &[],
        hazard_points: &[],
        cloud: &cloud,
        ground: &GroundSurface::Plane([0.0, 0.0, 1.0, 1.0]),
        pose: None,
        latency_s: 0.1,
        moving: &[],
    });
    assert_eq!((out.reason, out.twist), (SteerReason::NoGround, Twist::STOP), "{out:?}");
}

#[test]
fn obstacles_out_of_view_are_remembered_until_passed() {
    let mut pl = planner();
    let g = ground(3.0);
    // A post ahead-left: seen, it stays in the planner's memory as the rover draws level with it.
    let post = block(0.8, 0.85, 0.3, 0.35);
    let at = |x: f32| Some(Pose2D { x_m: x, y_m: 0.0, yaw_rad: 0.0 });
    plan(&mut pl, &post, &g, at(0.0));
    // 0.7 m later the post is beside the front corner, outside the view: a hard left would hit it.
    let out = plan(&mut pl, &[], &g, at(0.7));
    assert!(pl.merged.iter().any(|q| (q[0] - 0.1).abs() < 0.1 && (q[1] - 0.3).abs() < 0.1), "{:?}", pl.merged);
    assert!(out.twist.angular_radps.abs() < 1e-6, "no turning into the remembered post: {out:?}");
    // Driven past it: forgotten.
    plan(&mut pl, &[], &g, at(1.5));
    plan(&mut pl, &[], &g, at(2.0));
    assert!(pl.merged.is_empty(), "{:?}", pl.merged);
    // A remembered point back in view but not seen any more is dropped at once.
    let mut pl = planner();
    plan(&mut pl, &post, &g, at(0.0));
    plan(&mut pl, &[], &g, at(0.0));
    assert!(pl.merged.is_empty(), "the camera sees the post is gone");
}

#[test]
fn a_repeated_frame_does_not_change_what_comes_next() {
    // A simulator that holds an instant re-sends the same frame: the planner must end up where it would have.
    let g = ground(3.0);
    let a = block(1.0, 1.1, -0.3, 0.0);
    let b = block(0.9, 1.0, -0.3, 0.0);
    let pa = Some(Pose2D { x_m: 0.0, y_m: 0.0, yaw_rad: 0.0 });
    let pb = Some(Pose2D { x_m: 0.1, y_m: 0.0, yaw_rad: 0.05 });
    let mut once = planner();
    plan(&mut once, &a, &g, pa);
    let want = plan(&mut once, &b, &g, pb);
    let mut twice = planner();
    plan(&mut twice, &a, &g, pa);
    plan(&mut twice, &a, &g, pa);
    assert_eq!(plan(&mut twice, &b, &g, pb), want);
    assert_eq!(once.memory.len(), twice.memory.len());
}

#[test]
fn blind_camera_stops() {
    let mut pl = planner();
    let out = plan(&mut pl, &[], &[], None);
    assert_eq!((out.reason, out.twist), (SteerReason::NoGround, Twist::STOP));
    let few = ground(3.0)[..50].to_vec();
    assert_eq!(plan(&mut pl, &[], &few, None).reason, SteerReason::NoGround);
}

#[test]
fn missing_ground_behind_an_obstacle_is_not_a_drop_off() {
    let mut pl = planner();
    // The ground behind a box ahead is occluded; the box explains it.
    let g: Vec<_> = ground(3.0).into_iter().filter(|q| !(q[0] > 0.7 && q[1].abs() < 0.8)).collect();
    let obs = block(0.7, 0.75, -0.8, 0.8);
    let out = plan(&mut pl, &obs, &g, None);
    assert_ne!(out.reason, SteerReason::NoGround, "{out:?}");
}

#[test]
fn goal_bearing_steers_and_goal_reached_stops() {
    let mut pl = Planner::new(PlannerParams { goal: Some([2.0, 2.0]), ..Default::default() }).unwrap();
    let g = ground(3.0);
    let out = plan(&mut pl, &[], &g, Some(Pose2D::default()));
    assert!(out.twist.angular_radps > 0.0, "goal is to the left: {out:?}");
    assert!((out.goal_bearing_rad - std::f32::consts::FRAC_PI_4).abs() < 1e-5);
    let at = plan(&mut pl, &[], &g, Some(Pose2D { x_m: 1.9, y_m: 2.05, yaw_rad: 0.3 }));
    assert_eq!((at.reason, at.twist), (SteerReason::GoalReached, Twist::STOP));
    // Goal behind: turns towards it without driving away.
    let mut pl = Planner::new(PlannerParams { goal: Some([-3.0, 0.1]), ..Default::default() }).unwrap();
    let back = plan(&mut pl, &[], &g, Some(Pose2D::default()));
    assert!(back.twist.linear_mps.abs() < 1e-6 && back.twist.angular_radps > 0.0, "{back:?}");
}

#[test]
fn hysteresis_keeps_the_previous_gap() {
    let mut pl = planner();
    let g = ground(3.0);
    // A post dead ahead: left and right are equally good.
    let obs = block(1.0, 1.1, -0.05, 0.05);
    let first = plan(&mut pl, &obs, &g, None).heading_rad.unwrap();
    assert!(first.abs() > 0.0);
    // Nudge the post towards the chosen side: a fresh planner now prefers the other side...
    let shift = first.signum() * 0.03;
    let obs2 = block(1.0, 1.1, -0.05 + shift, 0.05 + shift);
    let fresh = plan(&mut planner(), &obs2, &g, None).heading_rad.unwrap();
    assert_eq!(fresh.signum(), -first.signum(), "the nudge alone flips the choice");
    // ...but the planner that already committed keeps its side.
    for _ in 0..5 {
        let h = plan(&mut pl, &obs2, &g, None).heading_rad.unwrap();
        assert_eq!(h.signum(), first.signum(), "stays on the side it chose");
    }
}

#[test]
fn a_wall_across_the_way_is_driven_round_its_open_end() {
    // A wall 2 m ahead from far right to y = 0.9; the goal straight behind it.
    let g = ground(3.0);
    let wall = block(2.0, 2.05, -2.0, 0.9);
    let at = Some(Pose2D::default());
    let mut routed = Planner::new(PlannerParams { goal: Some([5.0, 0.0]), ..Default::default() }).unwrap();
    let out = plan(&mut routed, &wall, &g, at);
    assert!(out.heading_rad.unwrap() > 10f32.to_radians() && out.twist.angular_radps > 0.0, "heads for the open end: {out:?}");
    // Without the route the sectors aim straight at the goal, into the wall.
    let mut straight = Planner::new(PlannerParams { goal: Some([5.0, 0.0]), route: false, ..Default::default() }).unwrap();
    let out = plan(&mut straight, &wall, &g, at);
    assert!(out.heading_rad.unwrap().abs() < 10f32.to_radians(), "{out:?}");
}

fn plan_moving(pl: &mut Planner, obstacles: &[[f32; 3]], cloud: &[[f32; 3]], pose: Option<Pose2D>, moving: &[MovingObstacle]) -> Plan {
    pl.plan(&PlanInput { obstacle_points: obstacles, hazard_points: &[], cloud, ground: &GroundSurface::Plane([0.0, 0.0, 1.0, 0.0]), pose, latency_s: 0.1, moving })
}

fn walker(position: [f32; 2], velocity: [f32; 2]) -> MovingObstacle {
    MovingObstacle { track_id: 7, position, velocity, radius_m: 0.25 }
}

#[test]
fn closing_speed_shortens_the_stopping_distance() {
    let pl = planner();
    for (d, l) in [(0.5f32, 0.1f32), (1.0, 0.3)] {
        assert!((pl.safe_speed_closing(d, l, 0.0) - pl.safe_speed(d, l)).abs() < 1e-5, "still: the plain formula");
        let (a, lt, c) = (pl.params().decel_mps2, l + pl.params().reaction_s, 0.6);
        let v = pl.safe_speed_closing(d, l, c);
        assert!(v < pl.safe_speed(d, l));
        // vL + v²/2a + c(L + v/a) = d: the gap is used up exactly.
        assert!((v * lt + v * v / (2.0 * a) + c * (lt + v / a) - d).abs() < 1e-4, "d={d} v={v}");
    }
    assert_eq!(pl.safe_speed_closing(0.05, 0.1, 1.0), 0.0, "closing faster than the gap allows: stop");
}

#[test]
fn a_walker_coming_head_on_is_avoided_before_it_is_close() {
    let g = ground(3.0);
    let w = walker([3.5, 0.0], [-0.6, 0.0]);
    let coming = plan_moving(&mut planner(), &[], &g, None, &[w]);
    assert_eq!(coming.reason, SteerReason::Obstacle, "{coming:?}");
    let th = coming.heading_rad.expect("a heading off its path is open");
    // Driving that heading at the commanded speed keeps the footprint off the walker's path.
    let v = coming.twist.linear_mps;
    for k in 0..30 {
        let t = k as f32 * 0.1;
        let (r, o) = ([v * t * th.cos(), v * t * th.sin()], w.at(t));
        assert!((r[0] - o[0]).hypot(r[1] - o[1]) > 0.2 + 0.25, "t {t}: {coming:?}");
    }
    // Standing still there it leaves more of the way ahead open, and going away it limits nothing.
    let still = plan_moving(&mut planner(), &[], &g, None, &[walker([3.5, 0.0], [0.0, 0.0])]);
    assert!(still.heading_rad.unwrap().abs() < th.abs(), "{still:?}");
    let away = plan_moving(&mut planner(), &[], &g, None, &[walker([1.2, 0.0], [0.6, 0.0])]);
    assert!(away.heading_rad.is_some() && away.twist.linear_mps > 0.0, "{away:?}");
}

#[test]
fn a_walker_about_to_cross_makes_the_rover_yield_and_one_going_away_does_not() {
    let g = ground(3.0);
    // 0.75 m ahead, 0.7 m to the right, walking left across the way at 0.6 m/s.
    let crossing = plan_moving(&mut planner(), &[], &g, None, &[walker([0.75, -0.7], [0.0, 0.6])]);
    assert_eq!(crossing.reason, SteerReason::Yield, "{crossing:?}");
    assert!(crossing.clearance_m < 0.35, "{crossing:?}");
    // Walking right, away from the way: no conflict.
    let leaving = plan_moving(&mut planner(), &[], &g, None, &[walker([0.75, -0.7], [0.0, -0.6])]);
    assert_eq!(leaving.reason, SteerReason::Clear, "{leaving:?}");
    assert!((leaving.twist.linear_mps - 0.5).abs() < 1e-6);
    assert!(crossing.twist.linear_mps < leaving.twist.linear_mps - 0.05, "{crossing:?}");
}

#[test]
fn something_coming_at_a_boxed_in_rover_makes_it_back_off_if_there_is_room() {
    let g = ground(3.0);
    let pose = Some(Pose2D::default());
    // Boxed in by a wall 0.15 m from the front with gaps too narrow; a walker 1 m ahead-left closes in.
    let mut wall = block(0.35, 0.4, -2.0, -0.1);
    wall.extend(block(0.35, 0.4, 0.1, 2.0));
    let w = walker([1.0, 0.3], [-0.8, -0.2]);
    let out = plan_moving(&mut planner(), &wall, &g, pose, &[w]);
    assert_eq!(out.reason, SteerReason::Yield, "{out:?}");
    assert!(out.twist.linear_mps < 0.0 && out.twist.angular_radps == 0.0, "backs off: {out:?}");
    // Without the walker it is only boxed in.
    let calm = plan_moving(&mut planner(), &wall, &g, pose, &[]);
    assert_eq!((calm.reason, calm.twist.linear_mps), (SteerReason::Blocked, 0.0), "{calm:?}");
    // An obstacle remembered right behind: no room to back off, so it stops.
    let mut pl = planner();
    let mut behind = wall.clone();
    behind.extend(block(-0.45, -0.4, -0.3, 0.3));
    let out = plan_moving(&mut pl, &behind, &g, pose, &[w]);
    assert_eq!((out.reason, out.twist), (SteerReason::Yield, Twist::STOP), "{out:?}");
    // Without odometry nothing behind is known: it stops too.
    let out = plan_moving(&mut planner(), &wall, &g, None, &[w]);
    assert_eq!(out.twist, Twist::STOP, "{out:?}");
    // A walker passing by, not towards the rover, is no reason to back off.
    let by = walker([1.0, 1.5], [0.0, 0.6]);
    let out = plan_moving(&mut planner(), &wall, &g, pose, &[by]);
    assert_eq!(out.reason, SteerReason::Blocked, "{out:?}");
}

