//! The agent as a process (`test-rover`: `rover-agent run`) against a real
//! station process: every way the agent can end commands a stop to the drive
//! first — SIGTERM (`systemctl stop`), SIGINT, SIGHUP, and a panic in a
//! thread outside the drive path. Each test runs alone (`timing_test_lock`).

use std::time::Duration;

use integration_tests::*;
use protocol::messages::DriveState;

fn bins() -> (std::path::PathBuf, std::path::PathBuf) {
    (std::path::PathBuf::from(env!("CARGO_BIN_EXE_test-station")), std::path::PathBuf::from(env!("CARGO_BIN_EXE_test-rover")))
}

fn driving(log: &std::path::Path) -> usize {
    log_lines(log).iter().filter(|l| l.state == Some(DriveState::Driving)).count()
}

/// Starts a station and a rover, waits until it drives; returns both and the log path.
fn driving_rover(dir: &std::path::Path, env: &[(&str, String)]) -> (StationProcess, RoverProcess, std::path::PathBuf) {
    let (station_bin, rover_bin) = bins();
    let paired = pair_in(dir, "rover-1");
    let station = StationProcess::spawn(&station_bin, &write_station_toml(dir, &paired, "127.0.0.1:0"));
    let log = dir.join("drive.jsonl");
    let rover = RoverProcess::spawn(&rover_bin, &write_rover_toml(dir, &paired, "rover-1", station.addr), &log, env);
    assert!(wait_for(Duration::from_secs(20), || (driving(&log) > 10).then_some(())).is_some(), "never drove");
    (station, rover, log)
}

#[test]
fn every_signal_that_ends_the_agent_stops_the_motors_first() {
    let _alone = timing_test_lock();
    for sig in ["TERM", "INT", "HUP"] {
        let dir = tempfile::tempdir().unwrap();
        let (_station, mut rover, log) = driving_rover(dir.path(), &[]);
        let t = unix_us();
        rover.signal(sig);
        let status = rover.wait_exit(Duration::from_secs(10)).unwrap_or_else(|| panic!("SIG{sig}: agent did not exit"));
        assert!(status.success(), "SIG{sig}: exit {status}");
        let lines = log_lines(&log);
        let last = lines.last().unwrap();
        assert_eq!((last.linear_mps, last.angular_radps), (0.0, 0.0), "SIG{sig}: last line {last:?}");
        assert_ne!(last.state, Some(DriveState::Driving), "SIG{sig}: {last:?}");
        // Once stopped, never driving again.
        let first_stop = lines.iter().position(|l| l.unix_us >= t && l.linear_mps == 0.0).unwrap();
        assert!(lines[first_stop..].iter().all(|l| l.linear_mps == 0.0), "SIG{sig}: drove after the stop");
        println!("SIG{sig}: stop {} ms after the signal", (lines[first_stop].unix_us - t) / 1000);
    }
}

#[test]
fn a_panic_outside_the_drive_path_stops_the_motors_and_ends_the_run() {
    let _alone = timing_test_lock();
    let dir = tempfile::tempdir().unwrap();
    let trigger = dir.path().join("panic-now");
    let env = [("TEST_ROVER_PANIC_WHEN", trigger.display().to_string())];
    let (_station, mut rover, log) = driving_rover(dir.path(), &env);
    std::fs::write(&trigger, b"").unwrap();
    let status = rover.wait_exit(Duration::from_secs(30)).expect("agent kept running after a panic");
    assert!(!status.success(), "a panicked agent exited 0");
    let lines = log_lines(&log);
    assert!(lines.iter().any(|l| l.state == Some(DriveState::Driving)), "never drove before the panic");
    let last = lines.last().unwrap();
    assert_eq!((last.linear_mps, last.angular_radps), (0.0, 0.0), "last line {last:?}");
    let first_stop_after_driving = lines.iter().rposition(|l| l.state == Some(DriveState::Driving)).unwrap() + 1;
    assert!(lines[first_stop_after_driving..].iter().all(|l| l.linear_mps == 0.0));
}

/// A rover that does not drive says why at the default log level: commands
/// it refuses (here: faster than its max_linear_mps) are warned about with the
/// reason, rate-limited; a station it cannot reach too.
#[test]
fn the_reason_a_rover_does_not_drive_is_logged_at_warn() {
    let _alone = timing_test_lock();
    let dir = tempfile::tempdir().unwrap();
    let (station_bin, rover_bin) = bins();
    let paired = pair_in(dir.path(), "rover-1");
    let station = StationProcess::spawn(&station_bin, &write_station_toml(dir.path(), &paired, "127.0.0.1:0"));
    let toml = write_rover_toml(dir.path(), &paired, "rover-1", station.addr);
    // DecodeProcessor commands 0.2-0.27 m/s: every command is beyond this limit.
    let mut text = std::fs::read_to_string(&toml).unwrap();
    text.push_str("[link.session]\nmax_linear_mps = 0.1\n");
    std::fs::write(&toml, text).unwrap();
    let err_path = dir.path().join("agent.log");
    let log = dir.path().join("drive.jsonl");
    let mut rover = RoverProcess::spawn_with_stderr(&rover_bin, &toml, &log, &[], std::fs::File::create(&err_path).unwrap().into());
    let warned = wait_for(Duration::from_secs(20), || {
        let t = std::fs::read_to_string(&err_path).unwrap_or_default();
        (t.contains("WARN") && t.contains("command rejected")).then_some(t)
    });
    // Long enough for several rejections: the warning is rate-limited, not repeated per command.
    std::thread::sleep(Duration::from_millis(2500));
    drop(station);
    std::thread::sleep(Duration::from_millis(1500));
    rover.signal("TERM");
    rover.wait_exit(Duration::from_secs(10));
    let text = warned.unwrap_or_else(|| panic!("no warning for the rejected commands:\n{}", std::fs::read_to_string(&err_path).unwrap_or_default()));
    assert!(text.contains("max_linear_mps"), "{text}");
    let all = std::fs::read_to_string(&err_path).unwrap();
    let n = all.matches("command rejected").count();
    assert!((1..=4).contains(&n), "{n} rejection warnings in ~3 s: not rate-limited\n{all}");
    assert!(all.contains("suppressed"), "{all}");
    assert!(log_lines(&log).iter().all(|l| l.state != Some(DriveState::Driving)), "drove on a refused command");
}
