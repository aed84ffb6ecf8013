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
        // The dashboard on a free port: tests run side by side.
        "[link]\nlisten = \"{listen}\"\n[link.tls]\nca_cert = {:?}\ncert = {:?}\nkey = {:?}\n[dashboard]\nlisten = \"127.0.0.1:0\"\n{extra}",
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
    let mut station = Command::new(workspace_bin("ground-station"))
        .args(["serve", "--config"])
        .arg(&config)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(station.stdout.take().unwrap()).lines();
    let addr: std::net::SocketAddr = loop {
        let line = out.next().expect("station exited before listening").unwrap();
        if let Some(a) = line.strip_prefix("listening ") {
            break a.trim().parse().unwrap();
        }
    };
    std::thread::spawn(move || for _ in out {});

    let rover = dir.path().join("pairing/rovers/rover-1");
    let tls = protocol::session::quic::TlsFiles {
        ca_cert: rover.join("ca.pem"),
        cert: rover.join("rover.pem"),
        key: rover.join("rover.key"),
    };
    let log = dir.path().join("drive.jsonl");
    let source = SyntheticSource::new(SyntheticParams { width: 424, height: 240, fps: 30.0, frames: None, seed: 3, pacing: Pacing::RealTime }).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let agent = rt.spawn(run_agent(
        AgentConfig::new("rover-1", addr, tls),
        Box::new(source),
        Box::new(LogDrive::open(&log).unwrap()),
        async {
            let _ = stop_rx.await;
        },
    ));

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
