//! The station as a separate process (the `test-station` bin: the real link
//! server) and the agent as another (`test-rover`: `rover-agent run`):
//! SIGSTOP (a hang), SIGCONT, SIGKILL (a crash) and a restart.
//!
//! Stop deadline, measured the way it is specified: on the rover's own clock,
//! from the arrival of the last command it applied (the first drive-log line
//! of that command) to the stop. The watchdog is a timer at arrival +
//! `command_timeout` (250 ms), so the figure is 250 ms plus the timer's
//! lateness and the hand-off to the drive thread (a few ms when idle). The
//! tolerance, 100 ms, is for OS scheduling on a loaded 2-core CI runner; it
//! does not depend on when the signal was sent or how long a command was in
//! flight. The two tests run alone (`timing_test_lock`), each agent in its own
//! process. The measured figures are printed.

use std::time::Duration;

use integration_tests::*;
use protocol::messages::DriveState;

const COMMAND_TIMEOUT_US: u64 = 250_000;
const TOLERANCE_US: u64 = 100_000;

/// The stop latency after `t`, checking that nothing drives until the station is back.
fn stop_after(log: &std::path::Path, t: u64) -> u64 {
    let lines = log_lines(log);
    let (latency, stop) = stop_latency_us(&lines, t);
    assert!(
        lines.iter().filter(|l| l.unix_us > stop.unix_us && l.unix_us < t + 600_000).all(|l| l.linear_mps == 0.0),
        "moved again before the station was back"
    );
    latency
}

fn driving_after(log: &std::path::Path, t: u64) -> usize {
    log_lines(log).iter().filter(|l| l.unix_us > t && l.state == Some(DriveState::Driving)).count()
}

#[test]
fn frozen_killed_and_restarted_station() {
    frozen_killed_restarted(false);
}

/// The same through the impairment relay at 5 % loss and 20 ± 10 ms each way.
#[test]
fn frozen_killed_and_restarted_station_over_lossy_link() {
    frozen_killed_restarted(true);
}

fn frozen_killed_restarted(with_relay: bool) {
    let _alone = timing_test_lock();
    let station_bin = std::path::PathBuf::from(env!("CARGO_BIN_EXE_test-station"));
    let rover_bin = std::path::PathBuf::from(env!("CARGO_BIN_EXE_test-rover"));
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let station = StationProcess::spawn(&station_bin, &write_station_toml(dir.path(), &paired, "127.0.0.1:0"));
    let addr = station.addr;
    let rt = rt();
    let relay = with_relay.then(|| {
        rt.block_on(integration_tests::relay::Relay::start(addr, integration_tests::relay::Impairment::lossy_wifi(), 11)).unwrap()
    });
    let target = relay.as_ref().map_or(addr, |r| r.local_addr());
    let mut rover = RoverProcess::spawn(&rover_bin, &write_rover_toml(dir.path(), &paired, "rover-1", target), &log, &[]);
    assert!(wait_for(Duration::from_secs(20), || (driving_after(&log, 0) > 10).then_some(())).is_some(), "never drove");

    // Hang: SIGSTOP for 1 s (at the rover's 1 s link-silence limit: it may redial).
    let t = unix_us();
    station.signal("STOP");
    std::thread::sleep(Duration::from_millis(1000));
    let frozen = stop_after(&log, t);
    station.signal("CONT");
    let t_cont = unix_us();
    assert!(wait_for(Duration::from_secs(5), || (driving_after(&log, t_cont) > 5).then_some(())).is_some(), "did not resume after SIGCONT");

    // Crash: SIGKILL.
    let t = unix_us();
    station.kill();
    std::thread::sleep(Duration::from_millis(1000));
    let killed = stop_after(&log, t);

    // Restart on the same port: the agent's backoff (≤ 500 ms, plus an unanswered attempt) finds it.
    let station2 = StationProcess::spawn(&station_bin, &write_station_toml(dir.path(), &paired, &addr.to_string()));
    let t_up = unix_us();
    let resumed = wait_for(Duration::from_secs(8), || {
        log_lines(&log).iter().find(|l| l.unix_us > t_up && l.state == Some(DriveState::Driving)).map(|l| l.unix_us - t_up)
    });
    assert!(resumed.is_some(), "did not drive after restart");
    rover.signal("TERM");
    assert!(rover.wait_exit(Duration::from_secs(10)).is_some_and(|s| s.success()), "agent did not exit cleanly on SIGTERM");
    drop(station2);
    drop(relay);
    println!(
        "relay {with_relay}: stop {} ms after the last command (SIGSTOP), {} ms (SIGKILL); driving {} ms after the restart",
        frozen / 1000,
        killed / 1000,
        resumed.unwrap_or(0) / 1000
    );
    let budget = COMMAND_TIMEOUT_US + TOLERANCE_US;
    assert!(frozen <= budget, "stop {} ms after the last command (SIGSTOP)", frozen / 1000);
    assert!(killed <= budget, "stop {} ms after the last command (SIGKILL)", killed / 1000);
}
