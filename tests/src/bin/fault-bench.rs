//! Fault series: counted trials of every fault the rover must survive, each
//! judged by the stop guarantee as it is specified.
//!
//! `cargo run --release -p integration-tests --bin fault-bench -- [--trials N] [--only SUBSTRING] [--json]`
//!
//! A trial: a fresh station process (`test-station`: the real link server),
//! the real agent (library, on its own runtime; synthetic 424×240 @ 30 fps
//! camera, log drive; as a `test-rover` process when its own wall clock is
//! the fault) dialing it through the in-process impairment relay.
//! Once the rover drives, the fault is applied, held, and lifted; then the
//! drive log (rover clock) is judged:
//! - **stop**: every fall from driving to stopped came ≤ 250 ms + 100 ms of
//!   scheduling after the arrival of the last command applied before it (the
//!   figure printed is the largest in the trial);
//! - **expired**: no twist was applied at or after its own validity
//!   (`valid_until_us`: the watchdog deadline or the command's expiry);
//! - **order**: the frames the applied commands answer never go backwards;
//! - **resumed**: the rover drove again after the fault was lifted, and how soon.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use integration_tests::relay::{GilbertElliott, Impairment, Relay};
use integration_tests::*;
use protocol::messages::DriveState;
use rover_agent::drive::log::{LogDrive, LogLine};
use rover_agent::link::run_agent;
use rover_agent::source::{Frame, FrameSource, SourceError, SourceInfo};

const COMMAND_TIMEOUT_US: u64 = 250_000;
const TOLERANCE_US: u64 = 100_000;

#[derive(Debug, Clone, Copy)]
enum Fault {
    /// The relay's impairment for `hold`.
    Link(Impairment),
    StationKill,
    StationFreeze,
    StationRestart,
    CameraStall,
    /// The wall clock of the station or the rover jumps by `offset_s` (libfaketime;
    /// the monotonic clock is left alone, as a real NTP step leaves it).
    WallClock { rover: bool, offset_s: i64 },
}

/// Debian's libfaketime (package `faketime`), for the wall-clock scenarios.
const LIBFAKETIME: &str = "/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1";

struct Scenario {
    name: String,
    fault: Fault,
    hold: Duration,
    /// The fault must stop the rover (else stopping is allowed, not required).
    must_stop: bool,
    /// The fault must not stop the rover by itself (it does not touch the link).
    must_not_stop: bool,
}

fn scenarios() -> Vec<Scenario> {
    let wifi = Impairment::lossy_wifi();
    let mut v = vec![
        Scenario { name: "station killed (SIGKILL), restarted".into(), fault: Fault::StationKill, hold: Duration::from_millis(1000), must_stop: true, must_not_stop: false },
        Scenario { name: "station frozen 1 s (SIGSTOP/SIGCONT)".into(), fault: Fault::StationFreeze, hold: Duration::from_millis(1000), must_stop: true, must_not_stop: false },
        Scenario { name: "station restarted (SIGTERM)".into(), fault: Fault::StationRestart, hold: Duration::from_millis(300), must_stop: true, must_not_stop: false },
    ];
    for ms in [100u64, 500, 1000, 3000, 10_000] {
        v.push(Scenario {
            name: format!("blackout {:.1} s", ms as f64 / 1000.0),
            fault: Fault::Link(Impairment { blackout: true, ..wifi }),
            hold: Duration::from_millis(ms),
            // Under 250 ms a command may still arrive just before it: stopping is allowed, not required.
            must_stop: ms >= 500,
            must_not_stop: false,
        });
    }
    for loss in [0.10, 0.30] {
        v.push(Scenario { name: format!("{:.0} % loss, 20 ± 10 ms", loss * 100.0), fault: Fault::Link(Impairment { loss, ..wifi }), hold: Duration::from_secs(3), must_stop: false, must_not_stop: false });
    }
    v.push(Scenario {
        name: "bursty loss (Gilbert–Elliott, 5 % average)".into(),
        fault: Fault::Link(Impairment { loss: 0.0, burst: Some(GilbertElliott::with_average(0.05, 5.0, 0.6)), ..wifi }),
        hold: Duration::from_secs(3),
        must_stop: false,
        must_not_stop: false,
    });
    v.push(Scenario { name: "reordering (20 %)".into(), fault: Fault::Link(Impairment { reorder: 0.2, ..wifi }), hold: Duration::from_secs(3), must_stop: false, must_not_stop: false });
    v.push(Scenario { name: "duplication (20 %)".into(), fault: Fault::Link(Impairment { duplicate: 0.2, ..wifi }), hold: Duration::from_secs(3), must_stop: false, must_not_stop: false });
    v.push(Scenario {
        name: "replayed datagrams (20 %, 1 s later)".into(),
        fault: Fault::Link(Impairment { duplicate: 0.2, duplicate_delay: Duration::from_secs(1), ..wifi }),
        hold: Duration::from_secs(3),
        must_stop: false,
        must_not_stop: false,
    });
    v.push(Scenario {
        name: "cap 2 Mbit/s (below the stream's rate)".into(),
        fault: Fault::Link(Impairment { rate_bps: Some(2_000_000), queue_ms: 50, ..wifi }),
        hold: Duration::from_secs(3),
        must_stop: false,
        must_not_stop: false,
    });
    v.push(Scenario { name: "camera stall 1 s".into(), fault: Fault::CameraStall, hold: Duration::from_millis(1000), must_stop: true, must_not_stop: false });
    if Path::new(LIBFAKETIME).exists() {
        for (rover, side) in [(false, "station"), (true, "rover")] {
            for offset_s in [3600i64, -3600] {
                v.push(Scenario {
                    name: format!("{side} wall clock jumps {:+} h", offset_s / 3600),
                    fault: Fault::WallClock { rover, offset_s },
                    hold: Duration::from_secs(3),
                    must_stop: false,
                    must_not_stop: true,
                });
            }
        }
    } else {
        eprintln!("{LIBFAKETIME} missing (apt install faketime): wall-clock scenarios skipped");
    }
    v
}

/// The synthetic camera, stalled (no frames at all) while `stalled` is set.
struct StallSwitch {
    inner: Box<dyn FrameSource>,
    stalled: Arc<AtomicBool>,
}

impl FrameSource for StallSwitch {
    fn info(&self) -> SourceInfo {
        self.inner.info()
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        while self.stalled.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(5));
        }
        self.inner.next_frame()
    }
}

#[derive(Debug, Default, Clone, serde::Serialize)]
struct Trial {
    /// Largest last-command → stop time in the trial (ms), over every fall from driving.
    max_stop_ms: Option<f64>,
    /// The rover stopped by itself (watchdog, link loss, camera stall) after the fault began.
    stopped: bool,
    late_stops: u32,
    expired_applied: u32,
    out_of_order: u32,
    resumed_ms: Option<f64>,
}

/// Judges the drive log; lines from `end_unix` on (the trial's own shutdown stop) are left out.
fn judge(lines: &[LogLine], fault_at_unix: u64, lifted_at_unix: u64, end_unix: u64) -> Trial {
    let lines: Vec<LogLine> = lines.iter().filter(|l| l.unix_us < end_unix).cloned().collect();
    let lines = &lines[..];
    let mut t = Trial::default();
    let driving = |l: &LogLine| l.state == Some(DriveState::Driving);
    let mut last_frame = None::<u64>;
    for (i, l) in lines.iter().enumerate() {
        if driving(l) {
            if l.valid_until_us.is_some_and(|v| l.t_us >= v) {
                t.expired_applied += 1;
            }
            if let (Some(prev), Some(f)) = (last_frame, l.frame_sequence) {
                if f < prev {
                    t.out_of_order += 1;
                }
            }
            last_frame = l.frame_sequence.or(last_frame);
        } else if i > 0 && driving(&lines[i - 1]) && l.linear_mps == 0.0 {
            let (lat, _) = stop_latency_us(&lines[..=i], lines[i - 1].unix_us);
            // The rover's own stops (watchdog, link loss, camera stall), not the station's commanded ones.
            if l.unix_us >= fault_at_unix && l.state != Some(DriveState::CommandedStop) {
                t.stopped = true;
            }
            t.max_stop_ms = Some(t.max_stop_ms.unwrap_or(0.0).max(lat as f64 / 1000.0));
            if lat > COMMAND_TIMEOUT_US + TOLERANCE_US {
                t.late_stops += 1;
            }
        }
    }
    t.resumed_ms = lines.iter().find(|l| l.unix_us > lifted_at_unix && driving(l)).map(|l| (l.unix_us - lifted_at_unix) as f64 / 1000.0);
    t
}

fn drives(log: &Path, after: u64) -> bool {
    log_lines(log).iter().filter(|l| l.unix_us > after && l.state == Some(DriveState::Driving)).count() > 5
}

fn trial(s: &Scenario, seed: u64, station_bin: &Path, rover_bin: &Path) -> anyhow::Result<Trial> {
    let dir = tempfile::tempdir()?;
    let paired = pair_in(dir.path(), "rover-1");
    let log = dir.path().join("drive.jsonl");
    let toml = write_station_toml(dir.path(), &paired, "127.0.0.1:0");
    // The wall-clock offset file libfaketime re-reads on every clock read.
    let clock_file = dir.path().join("faketime");
    std::fs::write(&clock_file, "+0\n")?;
    let faked = vec![
        ("LD_PRELOAD", LIBFAKETIME.to_string()),
        ("FAKETIME_TIMESTAMP_FILE", clock_file.display().to_string()),
        ("FAKETIME_NO_CACHE", "1".to_string()),
        ("FAKETIME_DONT_FAKE_MONOTONIC", "1".to_string()),
    ];
    let (station_env, rover_process): (&[(&str, String)], bool) = match s.fault {
        Fault::WallClock { rover: false, .. } => (&faked, false),
        Fault::WallClock { rover: true, .. } => (&[], true),
        _ => (&[], false),
    };
    let mut station = Some(StationProcess::spawn_with_env(station_bin, &toml, station_env));
    let addr = station.as_ref().unwrap().addr;
    // The relay and the agent on separate runtimes, as they would be separate machines.
    let relay_rt = rt();
    let base = Impairment::lossy_wifi();
    let relay = relay_rt.block_on(Relay::start(addr, base, seed))?;
    let agent_rt = rt();
    let stalled = Arc::new(AtomicBool::new(false));
    let source = Box::new(StallSwitch { inner: synthetic(424, 240, 30.0, None), stalled: stalled.clone() });
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let cfg = agent_config(&paired, "rover-1", relay.local_addr());
    // The agent as a process only when its own wall clock is faked; in this process otherwise.
    let mut rover = None;
    let agent = if rover_process {
        let toml = write_rover_toml(dir.path(), &paired, "rover-1", relay.local_addr());
        rover = Some(RoverProcess::spawn(rover_bin, &toml, &log, &faked));
        None
    } else {
        Some(agent_rt.spawn(run_agent(cfg, source, Box::new(LogDrive::open(&log)?), async {
            let _ = stop_rx.await;
        })))
    };
    anyhow::ensure!(wait_for(Duration::from_secs(20), || drives(&log, 0).then_some(())).is_some(), "never drove");
    std::thread::sleep(Duration::from_millis(500));
    let fault_at = unix_us();
    match s.fault {
        Fault::Link(imp) => {
            relay.set(imp);
            std::thread::sleep(s.hold);
            relay.set(base);
        }
        Fault::StationKill => {
            station.take().unwrap().kill();
            std::thread::sleep(s.hold);
            station = Some(StationProcess::spawn(station_bin, &write_station_toml(dir.path(), &paired, &addr.to_string())));
        }
        Fault::StationRestart => {
            let st = station.take().unwrap();
            st.signal("TERM");
            drop(st);
            std::thread::sleep(s.hold);
            station = Some(StationProcess::spawn(station_bin, &write_station_toml(dir.path(), &paired, &addr.to_string())));
        }
        Fault::StationFreeze => {
            station.as_ref().unwrap().signal("STOP");
            std::thread::sleep(s.hold);
            station.as_ref().unwrap().signal("CONT");
        }
        Fault::CameraStall => {
            stalled.store(true, Ordering::SeqCst);
            std::thread::sleep(s.hold);
            stalled.store(false, Ordering::SeqCst);
        }
        Fault::WallClock { offset_s, .. } => {
            std::fs::write(&clock_file, format!("{offset_s:+}\n"))?;
            std::thread::sleep(s.hold);
            // And back: a second jump, the other way.
            std::fs::write(&clock_file, "+0\n")?;
        }
    }
    let lifted_at = unix_us();
    // Resumes by itself (the agent's backoff is ≤ 500 ms); give it 6 s, and watch 1 s more.
    let _ = wait_for(Duration::from_secs(6), || drives(&log, lifted_at).then_some(()));
    std::thread::sleep(Duration::from_secs(1));
    let end_at = unix_us();
    let _ = stop_tx.send(());
    if let Some(agent) = agent {
        agent_rt.block_on(agent)??;
    }
    if let Some(mut r) = rover.take() {
        r.signal("TERM");
        r.wait_exit(Duration::from_secs(10));
    }
    drop(station);
    let mut lines = log_lines(&log);
    if let (Fault::WallClock { rover: true, offset_s }, true) = (s.fault, rover_process) {
        // The rover's log stamps carry its faked wall clock; put them back on the bench's.
        for l in lines.iter_mut().filter(|l| l.unix_us.abs_diff(fault_at) > 1_800_000_000) {
            l.unix_us = l.unix_us.wrapping_sub((offset_s * 1_000_000) as u64);
        }
    }
    Ok(judge(&lines, fault_at, lifted_at, end_at))
}

fn main() -> anyhow::Result<()> {
    let mut trials = 5u32;
    let mut only: Option<String> = None;
    let mut json = false;
    let mut a = std::env::args().skip(1);
    while let Some(k) = a.next() {
        match k.as_str() {
            "--trials" => trials = a.next().ok_or_else(|| anyhow::anyhow!("--trials N"))?.parse()?,
            "--only" => only = a.next(),
            "--json" => json = true,
            "--help" | "-h" => {
                println!("fault-bench [--trials N (5)] [--only SUBSTRING] [--json]");
                return Ok(());
            }
            other => anyhow::bail!("unknown argument {other:?} (see --help)"),
        }
    }
    // test-station sits beside this binary.
    let station_bin: PathBuf = std::env::current_exe()?.with_file_name("test-station");
    let rover_bin: PathBuf = std::env::current_exe()?.with_file_name("test-rover");
    for b in [&station_bin, &rover_bin] {
        anyhow::ensure!(b.exists(), "{} not built (cargo build -p integration-tests --bins)", b.display());
    }
    let mut failed = false;
    if !json {
        println!("| fault | trials | rover stopped itself | last command → stop, max ms | late stops | expired applied | out of order | resumed | resumed after, median / max ms |");
        println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    }
    for s in scenarios().iter().filter(|s| only.as_ref().is_none_or(|o| s.name.contains(o.as_str()))) {
        let mut rs = Vec::new();
        for i in 0..trials {
            match trial(s, 1000 + i as u64, &station_bin, &rover_bin) {
                Ok(t) => rs.push(t),
                Err(e) => {
                    eprintln!("{}: trial {i}: {e:#}", s.name);
                    rs.push(Trial::default());
                }
            }
        }
        let stopped = rs.iter().filter(|t| t.stopped).count();
        let max_stop = rs.iter().filter_map(|t| t.max_stop_ms).fold(None::<f64>, |m, x| Some(m.map_or(x, |m| m.max(x))));
        let late: u32 = rs.iter().map(|t| t.late_stops).sum();
        let expired: u32 = rs.iter().map(|t| t.expired_applied).sum();
        let ooo: u32 = rs.iter().map(|t| t.out_of_order).sum();
        let resumed: Vec<f64> = rs.iter().filter_map(|t| t.resumed_ms).collect();
        let ok = late == 0
            && expired == 0
            && ooo == 0
            && resumed.len() == rs.len()
            && (!s.must_stop || stopped == rs.len())
            && (!s.must_not_stop || stopped == 0);
        failed |= !ok;
        if json {
            println!("{}", serde_json::json!({"fault": s.name, "trials": rs}));
        } else {
            println!(
                "| {} | {} | {stopped}{} | {} | {late} | {expired} | {ooo} | {}/{} | {} / {} |",
                s.name,
                rs.len(),
                if s.must_stop {
                    " (required)"
                } else if s.must_not_stop {
                    " (must be 0)"
                } else {
                    ""
                },
                max_stop.map_or("–".into(), |m| format!("{m:.1}")),
                resumed.len(),
                rs.len(),
                (!resumed.is_empty()).then(|| percentile(&mut resumed.clone(), 0.5)).map_or("–".into(), |m| format!("{m:.0}")),
                resumed.iter().cloned().fold(None::<f64>, |m, x| Some(m.map_or(x, |m| m.max(x)))).map_or("–".into(), |m| format!("{m:.0}")),
            );
        }
    }
    if failed {
        anyhow::bail!("a guarantee failed in at least one trial (see the table)");
    }
    Ok(())
}
