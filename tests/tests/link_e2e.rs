//! End-to-end over real QUIC on 127.0.0.1: station server and rover agent in
//! one process (separate runtimes' worth of tasks), log drive on disk.

use std::sync::Arc;
use std::time::Duration;

use ground_station::link::{Server, ServerEvent};
use integration_tests::*;
use protocol::messages::{DriveState, SteerReason};
use rover_agent::drive::log::LogDrive;
use rover_agent::link::{run_agent, FrameTransport};

/// Commands come back and are applied in order: every Driving line of the log
/// has a newer command sequence than the one before, answers a frame no older
/// than the previous one, and carries that frame's speed.
#[test]
fn datagram_frames_and_commands_apply_in_order() {
    let summary = frames_and_commands_apply_in_order(FrameTransport::Datagrams);
    assert_eq!(summary.frames_as_datagrams, summary.frames_sent, "{summary:?}");
    // Every command the station sent (fresh ones and their early repeats) was in order and valid.
    assert_eq!(summary.commands_rejected, 0, "{summary:?}");
}

/// The same over the stream transport (one reliable uni stream per frame).
#[test]
fn stream_frames_and_commands_apply_in_order() {
    let summary = frames_and_commands_apply_in_order(FrameTransport::Stream);
    assert_eq!(summary.frames_as_datagrams, 0, "{summary:?}");
}

fn frames_and_commands_apply_in_order(transport: FrameTransport) -> rover_agent::link::RunSummary {
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let rt = rt();
    let (summary, processed) = rt.block_on(async {
        let server = Server::start(station_config(&paired), decode_factory(Duration::ZERO)).await.unwrap();
        let mut events = server.subscribe();
        let mut cfg = agent_config(&paired, "rover-1", server.local_addr());
        cfg.frame_transport = transport;
        let drive = Box::new(LogDrive::open(&log).unwrap());
        // A captured stream (3 s of 424×240 at 30 fps) replayed in real time; the run ends with it.
        let source = recorded_stream(dir.path(), 424, 240, 90);
        let summary = run_agent(cfg, source, drive, std::future::pending()).await.unwrap();
        let mut processed = vec![];
        while let Ok(e) = events.try_recv() {
            if let ServerEvent::FrameProcessed(r) = e {
                processed.push(r);
            }
        }
        server.shutdown().await;
        (summary, processed)
    });
    assert!(summary.source_ended);
    assert_eq!(summary.connections, 1);
    assert_eq!(summary.frames_captured, 90);
    // Loopback, small frames: nearly all get through (the first ones may precede the handshake).
    assert!(summary.frames_sent >= 75, "{summary:?}");
    assert!(processed.len() >= 60, "only {} frames processed", processed.len());
    // The station processed frames in increasing order.
    assert!(processed.windows(2).all(|w| w[0].frame_sequence < w[1].frame_sequence));
    let lines = log_lines(&log);
    let driving: Vec<_> = lines.iter().filter(|l| l.state == Some(DriveState::Driving)).collect();
    assert!(driving.len() >= 40, "only {} driving lines", driving.len());
    let mut last_cmd = 0;
    let mut last_frame = 0;
    for l in &driving {
        let (c, f) = (l.command_sequence.unwrap(), l.frame_sequence.unwrap());
        assert!(c >= last_cmd, "command {c} applied after {last_cmd}");
        assert!(f >= last_frame, "frame {f} answered after {last_frame}");
        assert_eq!(l.linear_mps, speed_for_frame(f), "twist of another frame applied");
        assert_eq!(l.reason, Some(SteerReason::Clear));
        last_cmd = c;
        last_frame = f;
    }
    assert!(summary.commands_applied >= 40, "{summary:?}");
    // The run ends stopped.
    let last = lines.last().unwrap();
    assert_eq!((last.linear_mps, last.angular_radps), (0.0, 0.0));
    // Latency accounted on the rover clock, stage by stage, in order.
    let l = summary.last_latency.expect("latency recorded");
    assert!(l.capture_us <= l.received_us && l.received_us <= l.processed_us, "{l:?}");
    assert!(l.processed_us <= l.command_applied_us + 2_000, "{l:?}"); // clock-offset estimate error
    assert!(l.command_applied_us - l.capture_us < 500_000, "{l:?}");
    summary
}

/// Link loss (station shut down) stops the rover at once; the agent keeps
/// retrying and drives again when a station is back on the same port.
#[test]
fn station_restart_stops_then_reconnects() {
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let rt = rt();
    rt.block_on(async {
        let server = Server::start(station_config(&paired), decode_factory(Duration::ZERO)).await.unwrap();
        let addr = server.local_addr();
        let cfg = agent_config(&paired, "rover-1", addr);
        let drive = Box::new(LogDrive::open(&log).unwrap());
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let agent = tokio::spawn(run_agent(cfg, synthetic(424, 240, 30.0, None), drive, async { let _ = stop_rx.await; }));
        let log2 = log.clone();
        let driving = move || log_lines(&log2).iter().filter(|l| l.state == Some(DriveState::Driving)).count();
        let d = driving.clone();
        assert!(tokio::task::spawn_blocking(move || wait_for(Duration::from_secs(5), || (d() > 5).then_some(()))).await.unwrap().is_some());
        let t_down = unix_us();
        server.shutdown().await;
        tokio::time::sleep(Duration::from_millis(600)).await;
        let lines = log_lines(&log);
        let first_stop = lines.iter().find(|l| l.unix_us >= t_down && l.state != Some(DriveState::Driving)).expect("no stop");
        assert!(first_stop.unix_us - t_down < 250_000, "stop {} ms after shutdown", (first_stop.unix_us - t_down) / 1000);
        assert!(lines.iter().filter(|l| l.unix_us > first_stop.unix_us).all(|l| l.linear_mps == 0.0), "moved with no station");
        // Station back on the same port: the agent reconnects within its backoff (≤ 500 ms, plus an unanswered attempt) and drives.
        let mut c2 = station_config(&paired);
        c2.listen = addr;
        let server2 = Server::start(c2, decode_factory(Duration::ZERO)).await.unwrap();
        let before = driving();
        let d = driving.clone();
        let back = tokio::task::spawn_blocking(move || wait_for(Duration::from_secs(6), || (d() > before + 5).then_some(()))).await.unwrap();
        assert!(back.is_some(), "did not drive again after the station came back");
        stop_tx.send(()).unwrap();
        let summary = agent.await.unwrap().unwrap();
        assert!(summary.connections >= 2, "{summary:?}");
        server2.shutdown().await;
    });
}

/// With datagrams refused by the rover's transport, commands take the
/// control-stream fallback and the rover still drives.
#[test]
fn commands_fall_back_to_the_stream_without_datagrams() {
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let summary = rt().block_on(async {
        let server = Server::start(station_config(&paired), decode_factory(Duration::ZERO)).await.unwrap();
        let mut cfg = agent_config(&paired, "rover-1", server.local_addr());
        cfg.transport.datagrams = false;
        let drive = Box::new(LogDrive::open(&log).unwrap());
        let s = run_agent(cfg, synthetic(424, 240, 30.0, Some(45)), drive, std::future::pending()).await.unwrap();
        server.shutdown().await;
        s
    });
    let driving = log_lines(&log).iter().filter(|l| l.state == Some(DriveState::Driving)).count();
    assert!(driving >= 20 && summary.commands_applied >= 20, "{driving} driving lines, {summary:?}");
    // Frames fall back to streams as well.
    assert_eq!(summary.frames_as_datagrams, 0, "{summary:?}");
}

/// Several rovers at once, each with its own processor: all of them drive.
#[test]
fn serves_several_rovers_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let ids = ["rover-a", "rover-b", "rover-c"];
    let paired: Vec<_> = ids.iter().map(|id| pair_in(dir.path(), id)).collect();
    let made = Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let m = made.clone();
    let factory: ground_station::link::ProcessorFactory = Arc::new(move |hello| {
        m.lock().unwrap().push(hello.rover_id.clone());
        Box::new(DecodeProcessor { delay: Duration::from_millis(5) })
    });
    let summaries = rt().block_on(async {
        let server = Server::start(station_config(&paired[0]), factory).await.unwrap();
        let mut agents = vec![];
        for (p, id) in paired.iter().zip(ids) {
            let cfg = agent_config(p, id, server.local_addr());
            let drive = Box::new(LogDrive::open(&dir.path().join(format!("{id}.jsonl"))).unwrap());
            agents.push(tokio::spawn(run_agent(cfg, synthetic(424, 240, 30.0, Some(60)), drive, std::future::pending())));
        }
        let mut out = vec![];
        for a in agents {
            out.push(a.await.unwrap().unwrap());
        }
        server.shutdown().await;
        out
    });
    let mut made = made.lock().unwrap().clone();
    made.sort();
    assert_eq!(made, ids, "one processor per rover");
    for (s, id) in summaries.iter().zip(ids) {
        assert_eq!(s.connections, 1, "{id}: {s:?}");
        let driving = log_lines(&dir.path().join(format!("{id}.jsonl"))).iter().filter(|l| l.state == Some(DriveState::Driving)).count();
        assert!(driving >= 15, "{id} drove only {driving} lines: {s:?}");
    }
}

/// A camera stall stops the rover (its own camera-stall timer, or the
/// station's StaleFrame stops, whichever first) and it drives again after.
#[test]
fn camera_stall_stops_then_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let src = StallingSource::new(synthetic(424, 240, 30.0, Some(120)), 30, Duration::from_millis(1500));
    let started = src.started_at.clone();
    rt().block_on(async {
        let server = Server::start(station_config(&paired), decode_factory(Duration::ZERO)).await.unwrap();
        let cfg = agent_config(&paired, "rover-1", server.local_addr());
        let drive = Box::new(LogDrive::open(&log).unwrap());
        run_agent(cfg, Box::new(src), drive, std::future::pending()).await.unwrap();
        server.shutdown().await;
    });
    let t = started.load(std::sync::atomic::Ordering::SeqCst);
    assert!(t > 0, "stall never happened");
    let lines = log_lines(&log);
    let stop = lines.iter().find(|l| l.unix_us >= t && l.state != Some(DriveState::Driving)).expect("no stop during the stall");
    // camera_stall_ms = 500 after the last frame (delivered just before the stall) + tolerance.
    assert!(stop.unix_us - t <= 600_000, "stopped {} ms into the stall", (stop.unix_us - t) / 1000);
    assert!(
        lines.iter().filter(|l| l.unix_us > stop.unix_us && l.unix_us < t + 1_400_000).all(|l| l.linear_mps == 0.0),
        "moved while the camera was stalled"
    );
    assert!(lines.iter().any(|l| l.unix_us > t + 1_500_000 && l.state == Some(DriveState::Driving)), "never resumed");
}
