//! The real `ground-station` binary end to end: `pair`, `serve --check-config`
//! on good and bad configs, then `serve` with the detection pipeline and
//! planner driving a rover (the agent library, synthetic D435 frames, log
//! drive) over QUIC on loopback — and the rover stopping by its watchdog when
//! the station process is killed.
//!
//! Stop deadline: 250 ms watchdog after the last command plus 100 ms for the
//! agent's wake-up, the drive hand-off and scheduling on a loaded 2-core runner
//! (the same budget as tests/tests/station_process.rs).

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use protocol::messages::DriveState;
use rover_agent::drive::log::{read_log, LogDrive, LogLine};
use rover_agent::link::{run_agent, AgentConfig};
use rover_agent::source::synthetic::{SyntheticParams, SyntheticSource};
use rover_agent::source::Pacing;
use integration_tests::workspace_bin;

const STOP_DEADLINE_US: u64 = 250_000 + 100_000;

fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64
}

fn lines(log: &Path) -> Vec<LogLine> {
    if log.exists() {
        read_log(log).expect("log drive output parses")
    } else {
        vec![]
    }
}

fn station_toml(dir: &Path, name: &str, listen: &str, extra: &str) -> PathBuf {
    let path = dir.join(name);
    let p = dir.join("pairing");
    let text = format!(
        // The dashboard and the Foxglove server on free ports: tests run side by side.
        "[link]\nlisten = \"{listen}\"\n[link.tls]\nca_cert = {:?}\ncert = {:?}\nkey = {:?}\n[dashboard]\nlisten = \"127.0.0.1:0\"\n[foxglove]\nlisten = \"127.0.0.1:0\"\n{extra}",
        p.join("ca.pem"),
        p.join("station.pem"),
        p.join("station.key")
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn pair(dir: &Path) {
    let out = Command::new(workspace_bin("ground-station")).args(["pair", "--rover-id", "rover-1", "--out"]).arg(dir.join("pairing")).output().unwrap();
    assert!(out.status.success(), "pair failed: {}", String::from_utf8_lossy(&out.stderr));
}

type Lines = std::io::Lines<std::io::BufReader<std::process::ChildStdout>>;

/// `ground-station serve ARGS --config CONFIG`, its stdout lines to read.
fn spawn_serve(config: &Path, args: &[&std::ffi::OsStr]) -> (std::process::Child, Lines) {
    let mut station = Command::new(workspace_bin("ground-station"))
        .arg("serve")
        .args(args)
        .arg("--config")
        .arg(config)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let out = std::io::BufReader::new(station.stdout.take().unwrap()).lines();
    (station, out)
}

/// The agent library as `rover-1` (synthetic 424×240 frames at 30 fps, log
/// drive into `log`) connected to `addr`; send on the sender to stop it.
fn start_rover(
    dir: &Path,
    addr: std::net::SocketAddr,
    log: &Path,
) -> (tokio::runtime::Runtime, tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<Result<rover_agent::link::RunSummary, rover_agent::link::AgentError>>) {
    let rover = dir.join("pairing/rovers/rover-1");
    let tls = protocol::session::quic::TlsFiles { ca_cert: rover.join("ca.pem"), cert: rover.join("rover.pem"), key: rover.join("rover.key") };
    let source = SyntheticSource::new(SyntheticParams { width: 424, height: 240, fps: 30.0, frames: None, seed: 3, pacing: Pacing::RealTime }).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let agent = rt.spawn(run_agent(AgentConfig::new("rover-1", addr, tls), Box::new(source), Box::new(LogDrive::open(log).unwrap()), async {
        let _ = stop_rx.await;
    }));
    (rt, stop_tx, agent)
}

#[test]
fn check_config_accepts_good_and_names_bad_configs() {
    let dir = tempfile::tempdir().unwrap();
    pair(dir.path());
    let good = station_toml(dir.path(), "station.toml", "127.0.0.1:0", "");
    let out = Command::new(workspace_bin("ground-station")).args(["serve", "--check-config", "--config"]).arg(&good).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // A bad value and an unknown table: refused at start, naming the file.
    for extra in ["[link.session]\ncommand_interval_ms = 500\n", "[planer]\nx = 1\n"] {
        let bad = station_toml(dir.path(), "bad-station.toml", "127.0.0.1:0", extra);
        let out = Command::new(workspace_bin("ground-station")).args(["serve", "--check-config", "--config"]).arg(&bad).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "accepted a bad config: {extra}");
        assert!(err.contains("bad-station.toml"), "error does not name the file: {err}");
    }
    // Missing TLS files are named too.
    std::fs::remove_file(dir.path().join("pairing/station.key")).unwrap();
    let out = Command::new(workspace_bin("ground-station")).args(["serve", "--check-config", "--config"]).arg(&good).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("station.key"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn served_rover_drives_then_stops_when_the_station_dies() {
    let dir = tempfile::tempdir().unwrap();
    pair(dir.path());
    let config = station_toml(dir.path(), "station.toml", "127.0.0.1:0", "");
    let (mut station, mut out) = spawn_serve(&config, &[]);
    let addr: std::net::SocketAddr = loop {
        let line = out.next().expect("station exited before listening").unwrap();
        if let Some(a) = line.strip_prefix("listening ") {
            break a.trim().parse().unwrap();
        }
    };
    std::thread::spawn(move || for _ in out {});
    let log = dir.path().join("drive.jsonl");
    let (rt, stop_tx, agent) = start_rover(dir.path(), addr, &log);

    // The station's pipeline and planner answer frames: commands arrive and are applied.
    let end = Instant::now() + Duration::from_secs(15);
    let answered = |l: &LogLine| l.command_sequence.is_some() && l.frame_sequence.is_some();
    while lines(&log).iter().filter(|l| answered(l)).count() < 20 {
        assert!(Instant::now() < end, "no commands from the served station: {:?}", lines(&log).last());
        std::thread::sleep(Duration::from_millis(20));
    }
    let applied: Vec<u64> = lines(&log).iter().filter_map(|l| l.command_sequence).collect();
    assert!(applied.windows(2).all(|w| w[0] <= w[1]), "commands applied out of order: {applied:?}");

    let t_kill = unix_us();
    station.kill().unwrap();
    station.wait().unwrap();
    std::thread::sleep(Duration::from_millis(1000));
    let after: Vec<LogLine> = lines(&log).into_iter().filter(|l| l.unix_us >= t_kill).collect();
    let stop = after
        .iter()
        .find(|l| l.state == Some(DriveState::WatchdogStop))
        .unwrap_or_else(|| panic!("no watchdog stop after the kill: {:?}", after.iter().take(3).collect::<Vec<_>>()));
    let latency = stop.unix_us - t_kill;
    eprintln!("watchdog stop {} ms after SIGKILL", latency / 1000);
    assert!(latency <= STOP_DEADLINE_US, "stop came {} ms after the kill", latency / 1000);
    assert!(after.iter().filter(|l| l.unix_us > stop.unix_us).all(|l| l.linear_mps == 0.0 && l.angular_radps == 0.0), "moved without a station");

    let _ = stop_tx.send(());
    let summary = rt.block_on(agent).unwrap().unwrap();
    assert!(summary.connections >= 1, "{summary:?}");
}

/// Logs go to stderr (stdout keeps `listening ADDR`): without colour codes
/// when stderr is not a terminal, or as one JSON object per line.
#[test]
fn logs_are_plain_on_a_pipe_or_json_lines() {
    let dir = tempfile::tempdir().unwrap();
    pair(dir.path());
    let config = station_toml(dir.path(), "station.toml", "127.0.0.1:0", "");
    for format in ["human", "json"] {
        let mut station = Command::new(workspace_bin("ground-station"))
            .args(["serve", "--log-format", format, "--config"])
            .arg(&config)
            .env_remove("RUST_LOG")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = std::io::BufReader::new(station.stdout.take().unwrap()).lines();
        let first = out.next().expect("station exited before listening").unwrap();
        assert!(first.starts_with("listening "), "{format}: stdout holds a log line: {first}");
        integration_tests::send_signal(station.id(), "TERM");
        let status = station.wait().unwrap();
        assert!(status.success(), "{format}: {status}");
        let mut err = String::new();
        std::io::Read::read_to_string(&mut station.stderr.take().unwrap(), &mut err).unwrap();
        assert!(err.contains("station listening"), "{format}: {err}");
        assert!(!err.contains('\x1b'), "{format}: colour codes on a pipe: {err:?}");
        if format == "json" {
            for line in err.lines().filter(|l| !l.trim().is_empty()) {
                let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("not a JSON line ({e}): {line}"));
                assert!(v["level"].is_string() && v["fields"]["message"].is_string(), "{line}");
            }
        }
    }
    let out = Command::new(workspace_bin("ground-station")).args(["serve", "--log-format", "xml", "--config"]).arg(&config).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("human or json"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// What `serve` shows besides commands, from outside the process: the
/// dashboard's snapshot and operator API, `/metrics`, a Foxglove client
/// receiving the cloud, and the MCAP file read back after a clean exit.
#[test]
fn serve_shows_its_view_on_the_dashboard_foxglove_and_in_mcap() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::{client::IntoClientRequest, http::HeaderValue, Message};

    let dir = tempfile::tempdir().unwrap();
    pair(dir.path());
    let config = station_toml(dir.path(), "station.toml", "127.0.0.1:0", "");
    let mcap_dir = dir.path().join("mcap");
    let (mut station, mut out) = spawn_serve(&config, &["--record-mcap".as_ref(), mcap_dir.as_os_str()]);
    let (mut addr, mut dashboard, mut foxglove, mut recording) = (None, None, None, None);
    while addr.is_none() || dashboard.is_none() || foxglove.is_none() || recording.is_none() {
        let line = out.next().expect("station exited before listening").unwrap();
        let mut words = line.splitn(2, ' ');
        let (k, v) = (words.next().unwrap_or(""), words.next().unwrap_or("").trim().to_string());
        match k {
            "listening" => addr = Some(v.parse::<std::net::SocketAddr>().unwrap()),
            "dashboard" => dashboard = Some(v),
            "foxglove" => foxglove = Some(v),
            "recording" => recording = Some(PathBuf::from(v)),
            _ => {}
        }
    }
    std::thread::spawn(move || for _ in out {});
    let (addr, dashboard, foxglove, recording) = (addr.unwrap(), dashboard.unwrap(), foxglove.unwrap(), recording.unwrap());
    assert!(recording.starts_with(&mcap_dir), "{}", recording.display());

    let log = dir.path().join("drive.jsonl");
    let (rt, stop_tx, agent) = start_rover(dir.path(), addr, &log);

    // The dashboard's snapshot: the rover, a frame with points, link numbers.
    let snapshot = |limit: Duration| -> serde_json::Value {
        let end = Instant::now() + limit;
        loop {
            let v: serde_json::Value = ureq::get(&format!("{dashboard}api/snapshot")).call().unwrap().into_json().unwrap();
            let r = &v["rovers"][0];
            if r["frame"]["points"]["x"].as_array().is_some_and(|a| !a.is_empty()) && r["link"]["frames_processed"].as_u64() > Some(5) {
                return v;
            }
            assert!(Instant::now() < end, "no frames on the dashboard: {v}");
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let v = snapshot(Duration::from_secs(20));
    let r = &v["rovers"][0];
    assert_eq!(r["id"], "rover-1");
    assert_eq!(r["connected"], true);
    assert!(r["link"]["fps"].as_f64().unwrap() > 0.0 && r["link"]["latency_p50_ms"].as_f64().is_some(), "{}", r["link"]);
    assert!(r["frame"]["depth"]["data"].as_str().is_some_and(|d| !d.is_empty()), "no depth thumbnail");

    // Operator requests: a stop reaches the rover; an unknown rover, a bad goal
    // and another origin's page are refused.
    let post = |path: &str, body: &str, origin: Option<&str>| {
        let mut req = ureq::post(&format!("{dashboard}{path}")).set("Content-Type", "application/json");
        if let Some(o) = origin {
            req = req.set("Origin", o);
        }
        match req.send_string(body) {
            Ok(r) => r.status(),
            Err(ureq::Error::Status(code, _)) => code,
            Err(e) => panic!("POST {path}: {e}"),
        }
    };
    assert_eq!(post("api/rovers/rover-1/stop", "", Some("http://evil.example")), 403);
    assert_eq!(post("api/rovers/rover-9/stop", "", None), 404);
    assert_eq!(post("api/rovers/rover-1/goal", r#"{"x": 1.0}"#, None), 400);
    assert_eq!(post("api/rovers/rover-1/goal", r#"{"x": 2.0, "y": 0.5}"#, None), 200);
    assert_eq!(post("api/rovers/rover-1/stop", "", None), 200);
    let end = Instant::now() + Duration::from_secs(10);
    while !lines(&log).iter().any(|l| l.reason == Some(protocol::messages::SteerReason::OperatorStop)) {
        assert!(Instant::now() < end, "the operator stop never reached the rover");
        std::thread::sleep(Duration::from_millis(50));
    }
    let v: serde_json::Value = ureq::get(&format!("{dashboard}api/snapshot")).call().unwrap().into_json().unwrap();
    assert_eq!(v["rovers"][0]["operator_stop"], true);
    assert_eq!(v["rovers"][0]["goal"], serde_json::json!([2.0, 0.5]));

    // Prometheus text with this rover's counters and latency quantiles.
    let metrics = ureq::get(&format!("{dashboard}metrics")).call().unwrap().into_string().unwrap();
    for want in ["station_frames_processed_total{rover=\"rover-1\"}", "station_capture_to_command_seconds{rover=\"rover-1\",quantile=\"0.99\"}", "station_stage_seconds{"] {
        assert!(metrics.contains(want), "no {want} in /metrics:\n{metrics}");
    }

    // A Foxglove client subscribes to the cloud and receives one.
    let port = foxglove.rsplit(':').next().unwrap().to_string();
    let cloud_bytes = rt.block_on(async {
        let mut req = format!("ws://127.0.0.1:{port}").into_client_request().unwrap();
        req.headers_mut().insert("sec-websocket-protocol", HeaderValue::from_static("foxglove.sdk.v1"));
        let (mut ws, _) = tokio_tungstenite::connect_async(req).await.expect("foxglove server accepts the client");
        let deadline = tokio::time::Instant::now() + Duration::from_secs(15);
        let mut subscribed = false;
        loop {
            let m = tokio::time::timeout_at(deadline, ws.next()).await.expect("a cloud within 15 s").unwrap().unwrap();
            match m {
                Message::Text(t) if !subscribed => {
                    let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                    if v["op"] == "advertise" {
                        if let Some(c) = v["channels"].as_array().unwrap().iter().find(|c| c["topic"] == "/rover-1/cloud") {
                            assert_eq!(c["schemaName"], "foxglove.PointCloud");
                            let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": c["id"]}]});
                            ws.send(Message::text(sub.to_string())).await.unwrap();
                            subscribed = true;
                        }
                    }
                }
                // Message data: opcode 1, our subscription id, a time, the protobuf payload.
                Message::Binary(b) if b.first() == Some(&1) && b.len() > 13 && u32::from_le_bytes(b[1..5].try_into().unwrap()) == 7 => {
                    let _ = ws.close(None).await;
                    break b[13..].to_vec();
                }
                _ => {}
            }
        }
    });
    assert!(cloud_bytes.len() > 100, "a cloud of {} bytes", cloud_bytes.len());
    assert!(cloud_bytes.windows(5).any(|w| w == b"class"), "the cloud's fields are not in the payload");

    // A clean exit closes the MCAP file: its summary lists every channel and schema.
    integration_tests::send_signal(station.id(), "TERM");
    assert!(station.wait().unwrap().success());
    let _ = stop_tx.send(());
    let _ = rt.block_on(agent);
    let bytes = std::fs::read(&recording).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a closed MCAP file has a summary");
    let counts = &summary.stats.as_ref().expect("statistics").channel_message_counts;
    let mut seen = std::collections::BTreeMap::new();
    for c in summary.channels.values() {
        let s = c.schema.as_ref().expect("every channel has a schema");
        assert_eq!((c.message_encoding.as_str(), s.encoding.as_str()), ("protobuf", "protobuf"), "{}", c.topic);
        seen.insert(c.topic.clone(), (s.name.clone(), counts.get(&c.id).copied().unwrap_or(0)));
    }
    for (topic, schema) in [("/rover-1/cloud", "foxglove.PointCloud"), ("/rover-1/scene", "foxglove.SceneUpdate"), ("/rover-1/depth", "foxglove.RawImage"), ("/tf", "foxglove.FrameTransform")] {
        let (name, n) = seen.get(topic).unwrap_or_else(|| panic!("no {topic} in the MCAP file: {seen:?}"));
        assert_eq!(name, schema, "{topic}");
        assert!(*n > 0, "{topic}: no messages");
    }
    // The synthetic camera has no odometry: /tf holds the camera mount only, one per frame.
    assert_eq!(seen["/tf"].1, seen["/rover-1/cloud"].1, "{seen:?}");
}

/// `pair` writes a station.toml beside the pairing folder and a rover.toml in
/// the rover's folder; each passes its binary's own `--check-config`, and a
/// second `pair` keeps them.
#[test]
fn pair_writes_configs_that_both_binaries_accept() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| Command::new(workspace_bin("ground-station")).arg("pair").args(args).arg("--out").arg(dir.path().join("pairing")).output().unwrap();
    let out = run(&["--rover-id", "rover-7", "--station-addr", "192.168.1.20:4433"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let station = dir.path().join("station.toml");
    let rover = dir.path().join("pairing/rovers/rover-7/rover.toml");
    assert!(text.contains(&format!("wrote {}", station.display())) && text.contains(&format!("wrote {}", rover.display())), "{text}");
    assert!(text.contains(&format!("ground-station serve --config {}", station.display())), "{text}");
    let check = Command::new(workspace_bin("ground-station")).args(["serve", "--check-config", "--config"]).arg(&station).output().unwrap();
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    // The synthetic camera: the test's rover-agent may be built without RealSense support.
    let check = Command::new(workspace_bin("rover-agent")).args(["run", "--check-config", "--camera", "synthetic", "--config"]).arg(&rover).output().unwrap();
    assert!(check.status.success(), "rover.toml: {}{}", String::from_utf8_lossy(&check.stdout), String::from_utf8_lossy(&check.stderr));
    let rover_text = std::fs::read_to_string(&rover).unwrap();
    assert!(rover_text.contains("station = \"192.168.1.20:4433\"") && rover_text.contains("rover_id = \"rover-7\""), "{rover_text}");
    // Again: the configs (maybe edited by now) are kept.
    std::fs::write(&station, std::fs::read_to_string(&station).unwrap() + "# edited\n").unwrap();
    let out = run(&["--rover-id", "rover-7"]);
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("kept"), "{}", String::from_utf8_lossy(&out.stdout));
    assert!(std::fs::read_to_string(&station).unwrap().ends_with("# edited\n"));
}

/// Reads `sd_notify` datagrams from `sock` until `done` holds for what arrived, or `timeout`.
fn notifications(sock: &std::os::unix::net::UnixDatagram, timeout: Duration, mut done: impl FnMut(&[String]) -> bool) -> Vec<String> {
    let deadline = Instant::now() + timeout;
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while !done(&got) {
        let left = deadline.saturating_duration_since(Instant::now());
        assert!(!left.is_zero(), "timed out; notifications so far: {got:?}");
        sock.set_read_timeout(Some(left)).unwrap();
        if let Ok(n) = sock.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    }
    got
}

/// A child killed when the test ends, however it ends.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn serve_and_the_agent_tell_systemd_ready_status_watchdog_and_stopping() {
    use std::os::unix::net::UnixDatagram;
    let dir = tempfile::tempdir().unwrap();
    pair(dir.path());
    let station_sock = UnixDatagram::bind(dir.path().join("station.notify")).unwrap();
    let rover_sock = UnixDatagram::bind(dir.path().join("rover.notify")).unwrap();
    // WatchdogSec=0.6: a ping every 300 ms.
    let watchdog = [("WATCHDOG_USEC", "600000")];
    let config = station_toml(dir.path(), "station.toml", "127.0.0.1:0", "");
    let mut station = KillOnDrop(Command::new(workspace_bin("ground-station"))
        .args(["serve", "--no-dashboard", "--no-foxglove", "--config"])
        .arg(&config)
        .env("NOTIFY_SOCKET", dir.path().join("station.notify"))
        .envs(watchdog)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap());
    let mut out = std::io::BufReader::new(station.0.stdout.take().unwrap()).lines();
    let addr = out.by_ref().map_while(Result::ok).find_map(|l| l.strip_prefix("listening ").map(str::to_string)).expect("listening line");
    std::thread::spawn(move || out.for_each(drop));
    let got = notifications(&station_sock, Duration::from_secs(10), |g| !g.is_empty());
    assert_eq!(got[0], format!("READY=1\nSTATUS=listening {addr}\n"));

    let rover_dir = dir.path().join("pairing/rovers/rover-1");
    let rover_toml = dir.path().join("rover.toml");
    std::fs::write(
        &rover_toml,
        format!("[link]\nrover_id = \"rover-1\"\nstation = \"{addr}\"\n[link.tls]\nca_cert = {:?}\ncert = {:?}\nkey = {:?}\n", rover_dir.join("ca.pem"), rover_dir.join("rover.pem"), rover_dir.join("rover.key")),
    )
    .unwrap();
    let mut rover = KillOnDrop(Command::new(workspace_bin("rover-agent"))
        .args(["run", "--camera", "synthetic", "--drive", "log"])
        .arg(dir.path().join("drive.jsonl"))
        .arg("--config")
        .arg(&rover_toml)
        .env("NOTIFY_SOCKET", dir.path().join("rover.notify"))
        .envs(watchdog)
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap());
    let count = |g: &[String], m: &str| g.iter().filter(|x| x.as_str() == m).count();
    // The agent: ready while it dials, then connected, and pinging all along.
    let connected = format!("STATUS=connected to {addr}\n");
    let got = notifications(&rover_sock, Duration::from_secs(30), |g| count(g, &connected) == 1 && count(g, "WATCHDOG=1\n") >= 3);
    assert_eq!(got[0], format!("READY=1\nSTATUS=dialing {addr}\n"), "{got:?}");
    // The station: the rover named in its status, and pinging.
    let got = notifications(&station_sock, Duration::from_secs(30), |g| g.iter().any(|m| m.contains("rovers connected: rover-1")) && count(g, "WATCHDOG=1\n") >= 3);
    assert!(got.iter().all(|m| m == "WATCHDOG=1\n" || m.starts_with("STATUS=")), "{got:?}");

    // SIGTERM: each says it is stopping, and exits cleanly.
    integration_tests::send_signal(rover.0.id(), "TERM");
    notifications(&rover_sock, Duration::from_secs(10), |g| count(g, "STOPPING=1\n") == 1);
    assert!(rover.0.wait().unwrap().success());
    integration_tests::send_signal(station.0.id(), "TERM");
    notifications(&station_sock, Duration::from_secs(10), |g| count(g, "STOPPING=1\n") == 1);
    assert!(station.0.wait().unwrap().success());
}
