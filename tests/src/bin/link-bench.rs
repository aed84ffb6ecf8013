//! Link benchmark: streams synthetic D435-like frames (848×480 @ 30 fps by
//! default) from the real agent to the real station over QUIC on loopback,
//! directly and through the impairment relay, and prints per-frame latency.
//!
//! `cargo run --release -p integration-tests --bin link-bench -- [--seconds N]
//!  [--width W --height H] [--processor decode|detect]`
//!
//! Scenarios: clean loopback; 5 % loss + 20 ± 10 ms each way; the same capped
//! at 20 Mbit/s; and the 20 Mbit/s cap with degradation disabled (one level),
//! to show what the degradation buys.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use ground_station::link::{ProcessorFactory, Server, ServerEvent};
use ground_station::processor::FrameProcessor;
use integration_tests::relay::{Impairment, Relay};
use integration_tests::*;
use rover_agent::drive::log::LogDrive;
use rover_agent::link::run_agent;

struct Opts {
    seconds: f64,
    width: u32,
    height: u32,
    detect: bool,
}

fn parse() -> anyhow::Result<Opts> {
    let mut o = Opts { seconds: 10.0, width: 848, height: 480, detect: false };
    let mut a = std::env::args().skip(1);
    while let Some(k) = a.next() {
        let mut v = || a.next().ok_or_else(|| anyhow::anyhow!("{k} needs a value"));
        match k.as_str() {
            "--seconds" => o.seconds = v()?.parse()?,
            "--width" => o.width = v()?.parse()?,
            "--height" => o.height = v()?.parse()?,
            "--processor" => o.detect = match v()?.as_str() {
                "decode" => false,
                "detect" => true,
                p => anyhow::bail!("--processor {p}: expected decode or detect"),
            },
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    anyhow::ensure!(o.seconds > 0.0, "--seconds must be > 0");
    Ok(o)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

struct Row {
    name: &'static str,
    captured: u64,
    processed: usize,
    skipped: usize,
    fps: f64,
    dropped: u64,
    reset: u64,
    cmd_p50: f64,
    cmd_p99: f64,
    applied_p50: f64,
    applied_p99: f64,
    max_age: f64,
    mean_kib: f64,
    level: (usize, usize),
}

async fn scenario(name: &'static str, o: &Opts, imp: Option<Impairment>, degrade: bool) -> anyhow::Result<Row> {
    let dir = tempfile::tempdir()?;
    let paired = pair_in(dir.path(), "bench-rover");
    let factory: ProcessorFactory = if o.detect {
        Arc::new(|_h| {
            Box::new(ground_station::detect_and_plan::DetectAndPlan::new(Default::default()).expect("default config"))
                as Box<dyn FrameProcessor>
        })
    } else {
        decode_factory(Duration::ZERO)
    };
    let server = Server::start(station_config(&paired), factory).await?;
    let relay = match imp {
        Some(i) => Some(Relay::start(server.local_addr(), i, 1).await?),
        None => None,
    };
    let target = relay.as_ref().map_or(server.local_addr(), |r| r.local_addr());
    let mut cfg = agent_config(&paired, "bench-rover", target);
    if !degrade {
        cfg.session.degrade.levels.truncate(1);
    }
    let records = Arc::new(Mutex::new((vec![], vec![], 0usize)));
    let mut events = server.subscribe();
    let rec = records.clone();
    let collector = tokio::spawn(async move {
        let mut seen = std::collections::HashSet::new();
        loop {
            match events.recv().await {
                Ok(ServerEvent::FrameProcessed(r)) => rec.lock().unwrap().0.push(r),
                Ok(ServerEvent::FrameSkipped { .. }) => rec.lock().unwrap().2 += 1,
                Ok(ServerEvent::Telemetry { telemetry, .. }) => {
                    if let Some(l) = telemetry.last_latency {
                        if seen.insert(l.frame_sequence) {
                            rec.lock().unwrap().1.push(l.command_applied_us.saturating_sub(l.capture_us) as f64 / 1000.0);
                        }
                    }
                }
                Ok(_) => {}
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(_) => return,
            }
        }
    });
    let frames = (o.seconds * 30.0) as u64;
    let drive = Box::new(LogDrive::open(&dir.path().join("drive.jsonl"))?);
    let summary = run_agent(cfg, synthetic(o.width, o.height, 30.0, Some(frames)), drive, std::future::pending()).await?;
    server.shutdown().await;
    collector.abort();
    let (recs, mut applied, skipped) = std::mem::take(&mut *records.lock().unwrap());
    let mut cmd: Vec<f64> = recs.iter().filter_map(|r| r.capture_to_command_ms).collect();
    let max_age = cmd.iter().cloned().fold(0.0, f64::max);
    let mean_kib = recs.iter().map(|r| r.payload_bytes as f64).sum::<f64>() / recs.len().max(1) as f64 / 1024.0;
    Ok(Row {
        name,
        captured: summary.frames_captured,
        processed: recs.len(),
        skipped,
        fps: recs.len() as f64 / o.seconds,
        dropped: summary.frames_dropped,
        reset: summary.frames_reset,
        cmd_p50: pct(&mut cmd, 0.5),
        cmd_p99: pct(&mut cmd, 0.99),
        applied_p50: pct(&mut applied, 0.5),
        applied_p99: pct(&mut applied, 0.99),
        max_age,
        mean_kib,
        level: (summary.final_level, summary.max_level),
    })
}

fn main() -> anyhow::Result<()> {
    let o = parse()?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let capped = Impairment { rate_bps: Some(20_000_000), queue_ms: 50, ..Impairment::lossy_wifi() };
    let runs: [(&'static str, Option<Impairment>, bool); 4] = [
        ("loopback", None, true),
        ("5% loss, 20±10 ms", Some(Impairment::lossy_wifi()), true),
        ("+ 20 Mbit/s cap", Some(capped), true),
        ("20 Mbit/s, no degrade", Some(capped), false),
    ];
    println!(
        "{}×{} @ 30 fps, {} s per scenario, processor: {}",
        o.width, o.height, o.seconds, if o.detect { "detect-and-plan" } else { "decode only" }
    );
    println!("| scenario | captured | processed | skipped at station | fps | dropped | reset | capture→cmd p50 / p99 ms | capture→applied p50 / p99 ms | max age processed ms | mean KiB/frame | level end/max |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (name, imp, degrade) in runs {
        let r = rt.block_on(scenario(name, &o, imp, degrade))?;
        println!(
            "| {} | {} | {} | {} | {:.1} | {} | {} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} | {:.0} | {}/{} |",
            r.name, r.captured, r.processed, r.skipped, r.fps, r.dropped, r.reset, r.cmd_p50, r.cmd_p99, r.applied_p50, r.applied_p99,
            r.max_age, r.mean_kib, r.level.0, r.level.1
        );
    }
    Ok(())
}
