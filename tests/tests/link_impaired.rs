//! The link through the impairment relay: 5 % loss and 20 ± 10 ms delay each
//! way (the Wi-Fi profile), plus blackouts.

use std::time::Duration;

use ground_station::link::{Server, ServerEvent};
use integration_tests::relay::{Impairment, Relay};
use integration_tests::*;
use protocol::messages::DriveState;
use rover_agent::drive::log::LogDrive;
use rover_agent::link::run_agent;

/// Same checks as the loopback happy path, through a lossy, jittery link:
/// commands apply in order, the station processes only fresh frames.
#[test]
fn lossy_link_still_drives_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let (summary, processed, relay_stats, recovered) = rt().block_on(async {
        let server = Server::start(station_config(&paired), decode_factory(Duration::ZERO)).await.unwrap();
        let relay = Relay::start(server.local_addr(), Impairment::lossy_wifi(), 42).await.unwrap();
        let mut events = server.subscribe();
        let cfg = agent_config(&paired, "rover-1", relay.local_addr());
        let drive = Box::new(LogDrive::open(&log).unwrap());
        let summary = run_agent(cfg, synthetic(424, 240, 30.0, Some(120)), drive, std::future::pending()).await.unwrap();
        let mut processed = vec![];
        while let Ok(e) = events.try_recv() {
            if let ServerEvent::FrameProcessed(r) = e {
                processed.push(r);
            }
        }
        let recovered = server.stats().frames_recovered.load(std::sync::atomic::Ordering::Relaxed);
        server.shutdown().await;
        (summary, processed, relay.stats(), recovered)
    });
    assert!(relay_stats.0.lost > 0 && relay_stats.1.lost > 0, "relay lost nothing: {relay_stats:?}");
    assert_eq!(summary.connections, 1, "{summary:?}");
    assert!(processed.len() >= 20, "only {} frames processed: {summary:?}", processed.len());
    assert!(processed.windows(2).all(|w| w[0].frame_sequence < w[1].frame_sequence));
    // Frames went as datagrams, and lost shards were made up by recovery shards, not waited for.
    assert!(summary.frames_as_datagrams > 0 && recovered > 0, "{recovered} frames recovered: {summary:?}");
    // No stale frame processed: capture → command stays under the station's 1 s frame-age limit.
    let max_age = processed.iter().filter_map(|r| r.capture_to_command_ms).fold(0.0, f64::max);
    assert!(max_age < 1000.0, "processed a frame {max_age} ms old");
    let lines = log_lines(&log);
    let driving: Vec<_> = lines.iter().filter(|l| l.state == Some(DriveState::Driving)).collect();
    assert!(driving.len() >= 20, "only {} driving lines", driving.len());
    for w in driving.windows(2) {
        assert!(w[0].command_sequence <= w[1].command_sequence && w[0].frame_sequence <= w[1].frame_sequence);
        assert_eq!(w[1].linear_mps, speed_for_frame(w[1].frame_sequence.unwrap()));
    }
    println!("lossy: {summary:?}, max processed frame age {max_age:.1} ms");
}

/// A 1 s blackout stops the rover within the watchdog timeout and it resumes
/// (on the same connection, or a redialed one: 1 s is the link-silence limit);
/// a 3 s one outlives the limit, and the rover redials and drives.
#[test]
fn blackouts_stop_then_recover() {
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    rt().block_on(async {
        let server = Server::start(station_config(&paired), decode_factory(Duration::ZERO)).await.unwrap();
        let relay = Relay::start(server.local_addr(), Impairment::lossy_wifi(), 7).await.unwrap();
        let cfg = agent_config(&paired, "rover-1", relay.local_addr());
        let drive = Box::new(LogDrive::open(&log).unwrap());
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let agent = tokio::spawn(run_agent(cfg, synthetic(424, 240, 30.0, None), drive, async {
            let _ = stop_rx.await;
        }));
        let l2 = log.clone();
        let driving_after = move |t: u64| log_lines(&l2).iter().filter(|l| l.unix_us > t && l.state == Some(DriveState::Driving)).count();
        let wait_driving = |t: u64, secs: u64| {
            let d = driving_after.clone();
            tokio::task::spawn_blocking(move || wait_for(Duration::from_secs(secs), || (d(t) > 5).then_some(())).is_some())
        };
        assert!(wait_driving(0, 10).await.unwrap(), "never drove");
        for (blackout_ms, reconnect) in [(1000u64, false), (3000, true)] {
            let t = unix_us();
            relay.set_blackout(true);
            tokio::time::sleep(Duration::from_millis(blackout_ms)).await;
            let lines = log_lines(&log);
            let stop = lines.iter().find(|l| l.unix_us >= t && l.state != Some(DriveState::Driving)).expect("no stop in blackout");
            let dt = stop.unix_us - t;
            // 250 ms watchdog from the last command, which may still have been in the
            // relay (one impaired one-way delay) when the blackout began, plus the
            // 100 ms scheduling tolerance of tests/tests/station_process.rs.
            let i = Impairment::lossy_wifi();
            let budget = 250_000 + (i.delay + i.jitter).as_micros() as u64 + 100_000;
            assert!(dt <= budget, "stopped {} ms into a blackout", dt / 1000);
            assert!(lines.iter().filter(|l| l.unix_us > stop.unix_us).all(|l| l.linear_mps == 0.0), "moved during blackout");
            relay.set_blackout(false);
            let t_back = unix_us();
            assert!(wait_driving(t_back, 8).await.unwrap(), "no recovery after a {blackout_ms} ms blackout");
            println!("blackout {blackout_ms} ms: stop after {} ms, reconnect expected: {reconnect}", dt / 1000);
        }
        stop_tx.send(()).unwrap();
        let s = agent.await.unwrap().unwrap();
        assert!(s.connections >= 2, "3 s blackout should have forced a reconnect: {s:?}");
        server.shutdown().await;
    });
}
