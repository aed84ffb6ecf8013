//! The station as a separate process (the `test-station` bin: the real link
//! server): SIGSTOP (a hang), SIGCONT, SIGKILL (a crash) and a restart.
//!
//! Stop deadline: the watchdog trips `command_timeout` = 250 ms after the last
//! valid command, which arrived before the signal, so the stop is due within
//! 250 ms of it. The tolerance covers the agent loop's 5 ms wake-up, the hand-off
//! to the drive thread and the log write (< 10 ms together when idle) plus OS
//! scheduling on a loaded 2-core CI runner shared with the station, agent and
//! compiler jobs: 100 ms. Through the impairment relay, add one impaired one-way
//! delay (20 + 10 ms): a command issued just before the signal lands that much
//! later and restarts the watchdog. The measured figure is printed.

use std::time::Duration;

use integration_tests::*;
use protocol::messages::DriveState;
use rover_agent::drive::log::LogDrive;
use rover_agent::link::run_agent;

const TOLERANCE_US: u64 = 100_000;

fn stop_after(log: &std::path::Path, t: u64) -> u64 {
    let lines = log_lines(log);
    let stop = lines
        .iter()
        .find(|l| l.unix_us >= t && l.state != Some(DriveState::Driving))
        .unwrap_or_else(|| panic!("no stop after the signal; last lines: {:?}", lines.iter().rev().take(3).collect::<Vec<_>>()));
    assert!(
        lines.iter().filter(|l| l.unix_us > stop.unix_us && l.unix_us < t + 600_000).all(|l| l.linear_mps == 0.0),
        "moved again before the station was back"
    );
    stop.unix_us - t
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
    let bin = std::path::PathBuf::from(env!("CARGO_BIN_EXE_test-station"));
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let station = StationProcess::spawn(&bin, &write_station_toml(dir.path(), &paired, "127.0.0.1:0"));
    let addr = station.addr;
    let rt = rt();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let relay = with_relay.then(|| {
        rt.block_on(integration_tests::relay::Relay::start(addr, integration_tests::relay::Impairment::lossy_wifi(), 11)).unwrap()
    });
    let cfg = agent_config(&paired, "rover-1", relay.as_ref().map_or(addr, |r| r.local_addr()));
    let drive = Box::new(LogDrive::open(&log).unwrap());
    let agent = rt.spawn(run_agent(cfg, synthetic(424, 240, 30.0, None), drive, async {
        let _ = stop_rx.await;
    }));
    assert!(wait_for(Duration::from_secs(10), || (driving_after(&log, 0) > 10).then_some(())).is_some(), "never drove");

    // Hang: SIGSTOP for 1 s (shorter than the 2 s idle timeout: the connection survives).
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

    // Restart on the same port: the agent's backoff (≤ 2 s) finds it.
    let station2 = StationProcess::spawn(&bin, &write_station_toml(dir.path(), &paired, &addr.to_string()));
    let t_up = unix_us();
    assert!(wait_for(Duration::from_secs(8), || (driving_after(&log, t_up) > 5).then_some(())).is_some(), "did not drive after restart");
    stop_tx.send(()).unwrap();
    let summary = rt.block_on(agent).unwrap().unwrap();
    drop(station2);
    drop(relay);
    println!("relay {with_relay}: stop after SIGSTOP: {} ms, after SIGKILL: {} ms; {summary:?}", frozen / 1000, killed / 1000);
    // Through the relay a command issued just before the signal is still in
    // flight for up to one impaired one-way delay, and it is valid when it
    // lands: the watchdog's 250 ms start from its arrival.
    let in_flight_us = if with_relay {
        let i = integration_tests::relay::Impairment::lossy_wifi();
        (i.delay + i.jitter).as_micros() as u64
    } else {
        0
    };
    let budget = 250_000 + in_flight_us + TOLERANCE_US;
    assert!(frozen <= budget, "stop {} ms after SIGSTOP", frozen / 1000);
    assert!(killed <= budget, "stop {} ms after SIGKILL", killed / 1000);
    assert!(summary.connections >= 2, "{summary:?}");
}
