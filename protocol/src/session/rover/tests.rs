//! Tests of the rover session (on a virtual clock).

use super::*;
use crate::session::tests::{hello, MS};
use crate::session::answer_ping;

fn accepted(timeout_us: u64) -> HelloReply {
    HelloReply::Accepted { protocol_version: PROTOCOL_VERSION, station_id: "s".into(), codec: CodecId::Raw16, command_timeout_us: timeout_us }
}

/// A rover session connected at t = 1 s with frame 0 sent.
fn connected_rover() -> (RoverSession, u64) {
    let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 1_000 * MS).unwrap();
    let t = 1_000 * MS;
    assert!(r.poll_connect(t));
    r.on_connected(hello(), t);
    r.on_hello_reply(accepted(250 * MS), t).unwrap();
    r.on_frame_captured(t);
    r.on_frame_send_started(0, t, t);
    r.on_frame_sent(0, t + MS);
    (r, t)
}

fn cmd(seq: u64, expires: u64, linear: f32) -> SteerCommand {
    SteerCommand {
        sequence: seq,
        frame_sequence: 0,
        issued_us: 0,
        expires_rover_us: expires,
        twist: Twist { linear_mps: linear, angular_radps: 0.0 },
        reason: SteerReason::Clear,
    }
}

#[test]
fn commands_apply_only_in_order_and_unexpired() {
    let (mut r, t) = connected_rover();
    assert!(r.on_command(cmd(5, t + 200 * MS, 0.5), t).is_ok());
    assert_eq!(r.drive(t).twist.linear_mps, 0.5);
    // Older and duplicate sequences are refused and do not replace the active one.
    assert_eq!(r.on_command(cmd(4, t + 200 * MS, 0.1), t), Err(CommandReject::NotNewer { got: 4, last: 5 }));
    assert_eq!(r.on_command(cmd(5, t + 200 * MS, 0.1), t), Err(CommandReject::NotNewer { got: 5, last: 5 }));
    assert_eq!(r.drive(t).twist.linear_mps, 0.5);
    // Expired on arrival.
    assert!(matches!(r.on_command(cmd(6, t - 1, 0.2), t), Err(CommandReject::Expired { .. })));
    // Expiry absurdly far ahead (bad clock offset).
    assert!(matches!(r.on_command(cmd(7, t + 10_000 * MS, 0.2), t), Err(CommandReject::ExpiryTooFar { .. })));
    // Non-finite / over-limit twist.
    assert_eq!(r.on_command(cmd(8, t + 100 * MS, f32::NAN), t), Err(CommandReject::BadTwist));
    assert_eq!(r.on_command(cmd(9, t + 100 * MS, 100.0), t), Err(CommandReject::BadTwist));
    // A command for a frame never sent.
    let mut c = cmd(10, t + 100 * MS, 0.3);
    c.frame_sequence = 99;
    assert_eq!(r.on_command(c, t), Err(CommandReject::UnknownFrame(99)));
    // Newer and valid: applied, even after gaps in the sequence.
    assert!(r.on_command(cmd(20, t + 200 * MS, 0.7), t + 10 * MS).is_ok());
    assert_eq!(r.drive(t + 10 * MS).twist.linear_mps, 0.7);
    assert_eq!(r.stats().commands_rejected, 7);
}

#[test]
fn command_expiry_stops_before_watchdog() {
    let (mut r, t) = connected_rover();
    r.on_command(cmd(1, t + 100 * MS, 0.5), t).unwrap();
    assert_eq!(r.drive(t + 99 * MS).state, DriveState::Driving);
    let out = r.drive(t + 100 * MS);
    assert_eq!((out.twist, out.state), (Twist::STOP, DriveState::WatchdogStop));
}

#[test]
fn watchdog_trips_at_timeout_and_resumes_only_on_fresh_command() {
    let (mut r, t) = connected_rover();
    r.on_frame_captured(t + 200 * MS);
    r.on_command(cmd(1, t + 900 * MS, 0.5), t).unwrap();
    assert_eq!(r.drive(t + 249 * MS).state, DriveState::Driving);
    let out = r.drive(t + 250 * MS);
    assert_eq!((out.twist, out.state), (Twist::STOP, DriveState::WatchdogStop));
    // Still stopped later; a stale repeat of the same command cannot revive it.
    assert!(r.on_command(cmd(1, t + 900 * MS, 0.5), t + 300 * MS).is_err());
    assert_eq!(r.drive(t + 300 * MS).state, DriveState::WatchdogStop);
    r.on_command(cmd(2, t + 900 * MS, 0.4), t + 310 * MS).unwrap();
    assert_eq!(r.drive(t + 310 * MS).twist.linear_mps, 0.4);
}

#[test]
fn stop_deadlines_are_wakeups_at_the_exact_instant() {
    let (mut r, t) = connected_rover();
    r.on_frame_captured(t);
    // Watchdog first (arrival + 250 ms, expiry later): the loop is woken exactly then.
    r.on_command(cmd(1, t + 900 * MS, 0.5), t).unwrap();
    let out = r.drive(t);
    assert_eq!(out.valid_until_us, Some(t + 250 * MS));
    let mut now = t;
    // Walk the loop as the I/O layer does: sleep until the wakeup, call drive.
    while r.drive(now).state == DriveState::Driving {
        r.on_frame_captured(now);
        now = r.next_wakeup_us(now).max(now + 1);
    }
    assert_eq!(now, t + 250 * MS, "stopped at {} µs, not at the watchdog deadline", now - t);
    // Expiry before the watchdog: that instant is the wakeup, and the validity.
    r.on_command(cmd(2, now + 120 * MS, 0.5), now).unwrap();
    assert_eq!(r.drive(now).valid_until_us, Some(now + 120 * MS));
    let mut w = now;
    while r.drive(w).state == DriveState::Driving {
        r.on_frame_captured(w);
        w = r.next_wakeup_us(w).max(w + 1);
    }
    assert_eq!(w, now + 120 * MS);
    // Stops carry no validity.
    assert_eq!(r.drive(w).valid_until_us, None);
}

#[test]
fn a_silent_station_is_given_up_at_link_silence_and_not_before() {
    let (mut r, t) = connected_rover();
    r.on_command(cmd(1, t + 200 * MS, 0.5), t).unwrap();
    // Pings or commands keep it alive.
    r.on_station_activity(t + 900 * MS);
    assert!(!r.poll_link_silence(t + 1_900 * MS));
    assert_eq!(r.state(), RoverLinkState::Connected);
    // Then silence: a wakeup just past the limit, and the link is dropped there.
    let due = r.next_wakeup_us(t + 1_900 * MS);
    assert!(due <= t + 1_900 * MS + 1, "{}", due - t);
    assert!(r.poll_link_silence(t + 1_900 * MS + 1));
    assert!(matches!(r.state(), RoverLinkState::Disconnected { .. }));
    assert_eq!(r.drive(t + 1_900 * MS + 1).twist, Twist::STOP);
    assert!(!r.poll_link_silence(t + 5_000 * MS), "a lost link is not lost twice");
}

#[test]
fn unanswered_dials_retry_at_the_minimum_delay_refusals_back_off() {
    let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
    let mut now = 0;
    for _ in 0..5 {
        assert!(r.poll_connect(now));
        r.on_dial_unanswered(now + 400 * MS);
        now += 400 * MS;
        assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 100 * MS });
        now += 100 * MS;
    }
    // A refusal still backs off from where the backoff stood (it was never grown above).
    assert!(r.poll_connect(now));
    r.on_link_lost(now);
    assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 100 * MS });
    assert!(r.poll_connect(now + 100 * MS));
    r.on_link_lost(now + 100 * MS);
    assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 300 * MS });
}

#[test]
fn camera_stall_is_a_wakeup() {
    let (mut r, t) = connected_rover();
    r.on_frame_captured(t);
    r.on_command(cmd(1, t + 900 * MS, 0.5), t).unwrap();
    // With commands renewed, the next stop deadline is the stall (500 ms after the last frame).
    let mut now = t;
    let mut seq = 2;
    while r.drive(now).state == DriveState::Driving {
        now = r.next_wakeup_us(now).max(now + 1);
        if now < t + 480 * MS {
            r.on_command(cmd(seq, now + 200 * MS, 0.5), now).unwrap();
            seq += 1;
        }
    }
    assert_eq!(r.drive(now).state, DriveState::CameraStall);
    assert!(now <= t + 500 * MS + 1, "stall noticed {} µs late", now - t - 500 * MS);
}

#[test]
fn station_timeout_tightens_but_never_loosens_the_watchdog() {
    let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
    r.poll_connect(0);
    r.on_connected(hello(), 0);
    r.on_hello_reply(accepted(5_000 * MS), 0).unwrap();
    assert_eq!(r.command_timeout_us(), 250 * MS);
    r.on_link_lost(0);
    r.poll_connect(1_000 * MS);
    r.on_connected(hello(), 1_000 * MS);
    r.on_hello_reply(accepted(100 * MS), 1_000 * MS).unwrap();
    assert_eq!(r.command_timeout_us(), 100 * MS);
}

#[test]
fn camera_stall_stops_even_with_fresh_commands() {
    let (mut r, t) = connected_rover();
    r.on_command(cmd(1, t + 900 * MS, 0.5), t + 450 * MS).unwrap();
    assert_eq!(r.drive(t + 500 * MS).state, DriveState::Driving);
    assert_eq!(r.drive(t + 501 * MS).state, DriveState::CameraStall);
    r.on_frame_captured(t + 520 * MS);
    r.on_command(cmd(2, t + 900 * MS, 0.5), t + 520 * MS).unwrap();
    assert_eq!(r.drive(t + 520 * MS).state, DriveState::Driving);
}

#[test]
fn stop_reasons_report_commanded_stop() {
    let (mut r, t) = connected_rover();
    let mut c = cmd(1, t + 100 * MS, 0.0);
    c.reason = SteerReason::StaleFrame;
    r.on_command(c, t).unwrap();
    assert_eq!(r.drive(t).state, DriveState::CommandedStop);
    // Giving way: standing is a commanded stop, backing off is driving.
    let mut c = cmd(2, t + 100 * MS, 0.0);
    c.reason = SteerReason::Yield;
    r.on_command(c, t + MS).unwrap();
    assert_eq!(r.drive(t + MS).state, DriveState::CommandedStop);
    let mut c = cmd(3, t + 100 * MS, -0.25);
    c.reason = SteerReason::Yield;
    r.on_command(c, t + 2 * MS).unwrap();
    let out = r.drive(t + 2 * MS);
    assert_eq!((out.state, out.twist.linear_mps), (DriveState::Driving, -0.25));
}

#[test]
fn link_loss_stops_at_once_and_reconnects_with_backoff() {
    let (mut r, t) = connected_rover();
    r.on_command(cmd(1, t + 200 * MS, 0.5), t).unwrap();
    r.on_link_lost(t + 10 * MS);
    assert_eq!(r.drive(t + 10 * MS).twist, Twist::STOP);
    assert!(r.on_command(cmd(2, t + 200 * MS, 0.5), t + 11 * MS).is_err(), "command accepted while disconnected");
    // Reconnect attempts: 100 ms, then 200, 400, capped at 500 ms.
    let mut now = t + 10 * MS;
    let mut delays = vec![];
    for _ in 0..7 {
        let due = match r.state() {
            RoverLinkState::Disconnected { retry_at_us } => retry_at_us,
            s => panic!("{s:?}"),
        };
        assert!(!r.poll_connect(due - 1));
        assert!(r.poll_connect(due));
        delays.push((due - now) / MS);
        now = due;
        r.on_link_lost(now); // dial failed
    }
    assert_eq!(delays, vec![100, 200, 400, 500, 500, 500, 500]);
    // A successful handshake resets the backoff; sequence numbering restarts per connection.
    now += 2000 * MS;
    assert!(r.poll_connect(now));
    r.on_connected(hello(), now);
    r.on_hello_reply(accepted(250 * MS), now).unwrap();
    r.on_frame_captured(now);
    r.on_frame_send_started(0, now, now);
    assert!(r.on_command(cmd(1, now + 200 * MS, 0.3), now).is_ok(), "sequence 1 refused on a new connection");
    r.on_link_lost(now);
    assert_eq!(r.state(), RoverLinkState::Disconnected { retry_at_us: now + 100 * MS });
}

#[test]
fn rejected_or_wrong_version_hello_disconnects() {
    let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
    r.poll_connect(0);
    r.on_connected(hello(), 0);
    assert!(matches!(r.on_hello_reply(HelloReply::Rejected { reason: "x".into() }, 0), Err(SessionError::Rejected(_))));
    assert!(matches!(r.state(), RoverLinkState::Disconnected { .. }));
    r.poll_connect(100 * MS);
    r.on_connected(hello(), 100 * MS);
    let bad = HelloReply::Accepted { protocol_version: 99, station_id: String::new(), codec: CodecId::Raw16, command_timeout_us: 0 };
    assert!(matches!(r.on_hello_reply(bad, 100 * MS), Err(SessionError::Version { got: 99 })));
    // A reply out of the blue is a protocol error.
    assert!(r.on_hello_reply(accepted(0), 100 * MS).is_err());
}

#[test]
fn handshake_timeout() {
    let mut r = RoverSession::new(RoverSessionConfig::default(), 30.0, 0).unwrap();
    r.poll_connect(0);
    r.on_connected(hello(), 0);
    assert!(!r.poll_handshake_timeout(2000 * MS));
    assert!(r.poll_handshake_timeout(2001 * MS));
    assert!(matches!(r.state(), RoverLinkState::Disconnected { .. }));
}

#[test]
fn frame_pacing_deadline_reset_and_degradation() {
    let (mut r, t) = connected_rover();
    assert_eq!(r.level_index(), 0);
    // Rate cap: after a send, the next frame must be captured ~one interval later.
    assert!(!r.can_send_frame(t + 2 * MS));
    let mut now = t + 40 * MS;
    assert!(r.can_send_frame(now));
    r.on_frame_send_started(1, now, now);
    assert!(!r.can_send_frame(now + 100 * MS), "second frame while one is in flight");
    assert_eq!(r.poll_frame_deadline(now + 250 * MS), None);
    assert_eq!(r.poll_frame_deadline(now + 251 * MS), Some(FrameAction::Reset(1)));
    r.on_frame_reset(1, now + 251 * MS);
    assert_eq!(r.level_index(), 0, "a single reset is tolerated");
    r.on_frame_send_started(2, now + 300 * MS, now + 300 * MS);
    r.on_frame_reset(2, now + 600 * MS);
    assert_eq!(r.level_index(), 1, "two resets within a second must degrade");
    assert_eq!(r.level().decimation, 2);
    // Slow sends (> 80 % of the 33 ms interval) degrade further, but only once per hold time.
    now += 700 * MS;
    for i in 3..6 {
        r.on_frame_send_started(i, now, now);
        now += 30 * MS;
        r.on_frame_sent(i, now);
    }
    assert_eq!(r.level_index(), 1, "degraded again within the hold time");
    now += 600 * MS;
    r.on_frame_send_started(6, now, now);
    now += 30 * MS;
    r.on_frame_sent(6, now);
    assert_eq!(r.level_index(), 2);
    assert_eq!(r.level().codec, Some(CodecId::DepthSensorPrecision));
    // Fast sends for the recover hold step back up one level at a time.
    for i in 7..200 {
        r.on_frame_send_started(i, now, now);
        now += 2 * MS;
        r.on_frame_sent(i, now);
        now += 31 * MS;
    }
    assert!(r.level_index() < 2, "never recovered");
    assert_eq!(r.stats().frames_reset, 2);
}

#[test]
fn failed_probes_back_off_the_recovery() {
    let (mut r, t) = connected_rover();
    let mut now = t + 100 * MS;
    let mut seq = 1;
    // Sends frames every 33 ms taking `took` each, for `ms`; returns the level after.
    let mut run = |r: &mut RoverSession, now: &mut u64, took: u64, ms: u64| {
        let end = *now + ms * MS;
        while *now < end {
            r.on_frame_send_started(seq, *now, *now);
            r.on_frame_sent(seq, *now + took * MS);
            seq += 1;
            *now += 33 * MS;
        }
        r.level_index()
    };
    assert_eq!(run(&mut r, &mut now, 30, 200), 1, "slow sends must degrade");
    // Healthy for a recover hold (3 s): step up, a probe.
    assert_eq!(run(&mut r, &mut now, 2, 3100), 0);
    // The better level is too much: back down, and the probe counts as failed.
    assert_eq!(run(&mut r, &mut now, 30, 200), 1);
    // Now it takes twice the hold to try again.
    assert_eq!(run(&mut r, &mut now, 2, 4000), 1, "re-probed before the doubled hold");
    assert_eq!(run(&mut r, &mut now, 2, 2200), 0);
    // This probe holds for a whole recover hold: the backoff resets.
    assert_eq!(run(&mut r, &mut now, 2, 3100), 0);
    assert_eq!(run(&mut r, &mut now, 30, 600), 1);
    assert_eq!(run(&mut r, &mut now, 2, 3400), 0, "backoff not reset after a good probe");
}

#[test]
fn late_arrivals_degrade_and_hold_back_recovery() {
    let (mut r, t) = connected_rover();
    let mut now = t + 100 * MS;
    let timing = |seq: u64, capture: u64, transit_ms: u64| FrameTiming {
        frame_sequence: seq,
        received_us: capture + transit_ms * MS,
        processed_us: capture + transit_ms * MS + MS,
        obstacles: 0,
    };
    // Frames `seqs`, 33 ms apart, each sent in 2 ms and reported `transit_ms` after capture.
    let mut run = |r: &mut RoverSession, seqs: std::ops::Range<u64>, transit_ms: u64| {
        for seq in seqs {
            r.on_frame_send_started(seq, now, now);
            r.on_frame_sent(seq, now + 2 * MS);
            r.on_frame_timing(timing(seq, now, transit_ms), now + (transit_ms + 5) * MS);
            now += 33 * MS;
        }
        r.level_index()
    };
    // Frames arriving 40 ms after capture: nothing to do.
    assert_eq!(run(&mut r, 1..20, 40), 0);
    // The sends stay fast but frames arrive 160 ms late (a queue past the agent): degrade.
    assert_eq!(run(&mut r, 20..26, 160), 1, "late frames did not degrade");
    // Fast sends for well over a recover hold, but arrivals at 80 ms (over 70 % of the limit): no step up.
    assert_eq!(run(&mut r, 26..150, 80), 1, "stepped up while frames arrived late");
    // Arrivals back to 30 ms: recovery after the hold.
    assert_eq!(run(&mut r, 150..260, 30), 0);
}

#[test]
fn rate_cap_is_judged_on_capture_times() {
    let (mut r, t) = connected_rover();
    // 30 fps source under the 30 fps cap: frame 1, captured at t, starts 8 ms late.
    r.on_frame_send_started(1, t, t + 8 * MS);
    r.on_frame_sent(1, t + 10 * MS);
    // Frame 2, captured one interval after frame 1, may go at once (counting
    // from the late start would have held it until t + 38 ms), even if its
    // capture stamp jitters early by several ms.
    assert!(!r.can_send_frame(t + 10 * MS));
    assert!(r.can_send_frame(t + 27 * MS));
    assert!(r.can_send_frame(t + 34 * MS));
    // A 10 fps cap on the 30 fps source lets through every third frame, whenever it starts.
    let mut cfg = RoverSessionConfig::default();
    cfg.degrade.levels.truncate(1);
    cfg.degrade.levels[0].max_fps = 10.0;
    let mut r = RoverSession::new(cfg, 30.0, t).unwrap();
    assert!(r.poll_connect(t));
    r.on_connected(hello(), t);
    r.on_hello_reply(accepted(250 * MS), t).unwrap();
    let mut sent = vec![];
    for i in 0..90u64 {
        // Capture stamps jitter by up to 9 ms.
        let capture = t + i * 100 * MS / 3 + [3, 9, 0, 3, 6][i as usize % 5] * MS;
        if r.can_send_frame(capture) {
            // Sending starts a few ms after capture and takes a few more.
            r.on_frame_send_started(i, capture, capture + 3 * MS);
            r.on_frame_sent(i, capture + 9 * MS);
            sent.push(i);
        }
    }
    assert_eq!(sent.len(), 30, "10 fps cap over 3 s sent {sent:?}");
    assert!(sent.windows(2).all(|w| w[1] - w[0] == 3), "{sent:?}");
}

#[test]
fn latency_accounted_on_one_clock() {
    let (mut r, t) = connected_rover();
    // Station clock = rover + 1 s.
    let p = r.poll_ping(t).unwrap();
    r.on_pong(answer_ping(p, t + 1_000_000 + 5 * MS), t + 10 * MS).unwrap();
    let mut c = cmd(1, t + 300 * MS, 0.5);
    c.issued_us = t + 1_000_000 + 41 * MS;
    r.on_command(c, t + 45 * MS).unwrap();
    r.drive(t + 46 * MS);
    // The timing report arrives after the command it belongs to.
    r.on_frame_timing(FrameTiming { frame_sequence: 0, received_us: t + 20 * MS, processed_us: t + 40 * MS, obstacles: 1 }, t + 47 * MS);
    let l = r.last_latency().unwrap();
    assert_eq!(
        (l.frame_sequence, l.capture_us, l.received_us, l.processed_us, l.command_issued_us, l.command_applied_us),
        (0, t, t + 20 * MS, t + 40 * MS, t + 41 * MS, t + 46 * MS)
    );
    let tel = r.poll_telemetry(t + 50 * MS).unwrap();
    assert_eq!(tel.last_latency, Some(l));
    assert_eq!(tel.link.commands_applied, 1);
}
