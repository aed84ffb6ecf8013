//! Soak: M minutes at 30 fps through the impairment relay (5 % loss,
//! 20 ± 10 ms) with a 3 s blackout every minute.
//!
//! `cargo run --release -p integration-tests --bin soak-bench -- [--minutes M (10)] [--blackout-s S (3)]`
//!
//! The station (the real link server, in this process, with the relay) and
//! the agent as its own process (`test-rover`: `rover-agent run`, synthetic
//! 848×480 camera, log drive). Reports both processes' resident memory after
//! the first minute's warm-up and at the end, the station's capture→command
//! latency before the first blackout (the baseline), and for each blackout
//! how long after it ended the latency was back to normal: the first frame
//! from which the next 10 processed frames have a median ≤ 1.5 × the
//! baseline median and none over the baseline p99 × 1.5.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ground_station::link::{Server, ServerEvent};
use integration_tests::relay::{Impairment, Relay};
use integration_tests::*;

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

fn main() -> anyhow::Result<()> {
    let mut minutes = 10u64;
    let mut blackout_s = 3.0f64;
    let mut a = std::env::args().skip(1);
    while let Some(k) = a.next() {
        match k.as_str() {
            "--minutes" => minutes = a.next().ok_or_else(|| anyhow::anyhow!("--minutes M"))?.parse()?,
            "--blackout-s" => blackout_s = a.next().ok_or_else(|| anyhow::anyhow!("--blackout-s S"))?.parse()?,
            "--help" | "-h" => {
                println!("soak-bench [--minutes M (10)] [--blackout-s S (3)]");
                return Ok(());
            }
            other => anyhow::bail!("unknown argument {other:?} (see --help)"),
        }
    }
    let rover_bin = std::env::current_exe()?.with_file_name("test-rover");
    anyhow::ensure!(rover_bin.exists(), "{} not built (cargo build -p integration-tests --bins)", rover_bin.display());
    let rt = rt();
    let dir = tempfile::tempdir()?;
    let paired = pair_in(dir.path(), "rover-1");
    let server = rt.block_on(Server::start(station_config(&paired), decode_factory(Duration::ZERO)))?;
    let relay = rt.block_on(Relay::start(server.local_addr(), Impairment::lossy_wifi(), 7))?;
    // (time since start in s, capture→command ms) of every processed frame.
    let frames: Arc<Mutex<Vec<(f64, f64)>>> = Default::default();
    let t0 = Instant::now();
    {
        let mut events = server.subscribe();
        let frames = frames.clone();
        rt.spawn(async move {
            loop {
                match events.recv().await {
                    Ok(ServerEvent::FrameProcessed(r)) => {
                        if let Some(c) = r.capture_to_command_ms {
                            frames.lock().unwrap().push((t0.elapsed().as_secs_f64(), c));
                        }
                    }
                    Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                    Err(_) => return,
                }
            }
        });
    }
    let log = dir.path().join("drive.jsonl");
    let mut rover = RoverProcess::spawn(&rover_bin, &write_rover_toml(dir.path(), &paired, "rover-1", relay.local_addr()), &log, &[]);
    let pid = rover.child.id();
    let me = std::process::id();
    let mut blackouts: Vec<(f64, f64)> = Vec::new();
    let mut rss_start = None;
    for minute in 0..minutes {
        // First 50 s of each minute normal, then the blackout, then the rest.
        let at = Duration::from_secs(minute * 60 + 50);
        std::thread::sleep(at.saturating_sub(t0.elapsed()));
        if minute == 0 {
            rss_start = Some((rss_kib(me), rss_kib(pid)));
        }
        let b0 = t0.elapsed().as_secs_f64();
        relay.set_blackout(true);
        std::thread::sleep(Duration::from_secs_f64(blackout_s));
        relay.set_blackout(false);
        blackouts.push((b0, t0.elapsed().as_secs_f64()));
        eprintln!("minute {}: blackout {b0:.1}–{:.1} s", minute + 1, blackouts.last().unwrap().1);
    }
    std::thread::sleep(Duration::from_secs(60 * minutes).saturating_sub(t0.elapsed()));
    let rss_end = (rss_kib(me), rss_kib(pid));
    rover.signal("TERM");
    let status = rover.wait_exit(Duration::from_secs(10));
    rt.block_on(server.shutdown());
    let f = frames.lock().unwrap().clone();
    let first_b = blackouts.first().map_or(f64::MAX, |b| b.0);
    let mut base: Vec<f64> = f.iter().filter(|(t, _)| *t > 10.0 && *t < first_b).map(|(_, c)| *c).collect();
    let (base_p50, base_p99) = (percentile(&mut base, 0.5), percentile(&mut base, 0.99));
    println!("{minutes} min at 30 fps (848×480) through 5 % loss + 20 ± 10 ms, {blackout_s} s blackout every minute");
    println!("processed frames: {} ({:.1} fps overall); agent exit on SIGTERM: {status:?}", f.len(), f.len() as f64 / t0.elapsed().as_secs_f64());
    println!("baseline capture→command before the first blackout: p50 {base_p50:.1} ms, p99 {base_p99:.1} ms");
    let kib = |v: Option<u64>| v.map_or("?".into(), |k| format!("{:.1} MiB", k as f64 / 1024.0));
    let (s_me, s_rover) = rss_start.unwrap_or((None, None));
    println!("resident memory, station + relay process: {} at 50 s → {} at the end", kib(s_me), kib(rss_end.0));
    println!("resident memory, agent process: {} at 50 s → {} at the end", kib(s_rover), kib(rss_end.1));
    println!("| blackout | ended at s | back to normal after ms | frames in the next 10 s |");
    println!("| --- | --- | --- | --- |");
    let mut worst = 0.0f64;
    for (i, (_, end)) in blackouts.iter().enumerate() {
        let after: Vec<&(f64, f64)> = f.iter().filter(|(t, _)| t > end).collect();
        let normal = after.windows(10).find(|w| {
            let mut v: Vec<f64> = w.iter().map(|(_, c)| *c).collect();
            percentile(&mut v, 0.5) <= 1.5 * base_p50 && v.iter().all(|c| *c <= 1.5 * base_p99)
        });
        let back_ms = normal.map(|w| (w[0].0 - end) * 1000.0);
        worst = worst.max(back_ms.unwrap_or(f64::INFINITY));
        let n10 = after.iter().filter(|(t, _)| *t < end + 10.0).count();
        println!("| {} | {end:.1} | {} | {n10} |", i + 1, back_ms.map_or("never".into(), |m| format!("{m:.0}")));
    }
    println!("worst recovery: {worst:.0} ms");
    Ok(())
}
