//! Load: N rovers at 30 fps (848×480, lossless) against one station.
//!
//! `cargo run --release -p integration-tests --bin load-bench -- [--rovers 1,2,4,8,16] [--seconds S] [--processor decode|detect]`
//!
//! One real station (the link server, in this process) and N real agents
//! (library, each with its own pairing, 30 pre-rendered frames cycled at
//! 30 fps so rendering does not compete with the link) over QUIC on
//! 127.0.0.1. Per N: each rover's processed fps and p99 capture→command,
//! the slowest rover, and the degradation levels reached. Saturation is the
//! first N whose median rover falls under 27 fps; past it every rover should
//! degrade and none starve (its fps stays above zero).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ground_station::link::{ProcessorFactory, Server, ServerEvent};
use ground_station::processor::FrameProcessor;
use integration_tests::*;
use rover_agent::drive::log::LogDrive;
use rover_agent::link::run_agent;

struct RoverRow {
    fps: f64,
    p99: f64,
    max_level: usize,
}

async fn run(n: usize, seconds: f64, detect: bool) -> anyhow::Result<Vec<RoverRow>> {
    let dir = tempfile::tempdir()?;
    let ids: Vec<String> = (0..n).map(|i| format!("rover-{i}")).collect();
    let paired: Vec<_> = ids.iter().map(|id| pair_in(dir.path(), id)).collect();
    let factory: ProcessorFactory = if detect {
        Arc::new(|_h| Box::new(ground_station::detect_and_plan::DetectAndPlan::new(Default::default()).expect("default config")) as Box<dyn FrameProcessor>)
    } else {
        decode_factory(Duration::ZERO)
    };
    let server = Server::start(station_config(&paired[0]), factory).await?;
    let records: Arc<Mutex<HashMap<String, Vec<f64>>>> = Default::default();
    let mut events = server.subscribe();
    let rec = records.clone();
    let collector = tokio::spawn(async move {
        loop {
            match events.recv().await {
                Ok(ServerEvent::FrameProcessed(r)) => {
                    if let Some(c) = r.capture_to_command_ms {
                        rec.lock().unwrap().entry(r.rover_id.clone()).or_default().push(c);
                    }
                }
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(_) => return,
            }
        }
    });
    let frames = (seconds * 30.0) as u64;
    let mut agents = Vec::new();
    for (id, p) in ids.iter().zip(&paired) {
        let cfg = agent_config(p, id, server.local_addr());
        let drive = Box::new(LogDrive::open(&dir.path().join(format!("{id}.jsonl")))?);
        agents.push(tokio::spawn(run_agent(cfg, prerendered(848, 480, 30.0, frames, 30), drive, std::future::pending())));
    }
    let mut levels = Vec::new();
    for a in agents {
        levels.push(a.await??.max_level);
    }
    server.shutdown().await;
    collector.abort();
    let mut recs = std::mem::take(&mut *records.lock().unwrap());
    Ok(ids
        .iter()
        .zip(levels)
        .map(|(id, max_level)| {
            let mut v = recs.remove(id).unwrap_or_default();
            RoverRow { fps: v.len() as f64 / seconds, p99: percentile(&mut v, 0.99), max_level }
        })
        .collect())
}

fn main() -> anyhow::Result<()> {
    let mut ns = vec![1usize, 2, 4, 8, 16];
    let mut seconds = 10.0;
    let mut detect = false;
    let mut a = std::env::args().skip(1);
    while let Some(k) = a.next() {
        match k.as_str() {
            "--rovers" => ns = a.next().ok_or_else(|| anyhow::anyhow!("--rovers 1,2,4"))?.split(',').map(str::parse).collect::<Result<_, _>>()?,
            "--seconds" => seconds = a.next().ok_or_else(|| anyhow::anyhow!("--seconds S"))?.parse()?,
            "--processor" => detect = a.next().as_deref() == Some("detect"),
            "--help" | "-h" => {
                println!("load-bench [--rovers 1,2,4,8,16] [--seconds S (10)] [--processor decode|detect]");
                return Ok(());
            }
            other => anyhow::bail!("unknown argument {other:?} (see --help)"),
        }
    }
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    println!("848×480 @ 30 fps lossless, {seconds} s per N, processor: {}", if detect { "detect-and-plan" } else { "decode only" });
    println!("| rovers | fps per rover: median / min | p99 capture→command ms: median / worst rover | degradation level max: median / max | saturated |");
    println!("| --- | --- | --- | --- | --- |");
    for n in ns {
        let rows = rt.block_on(run(n, seconds, detect))?;
        let mut fps: Vec<f64> = rows.iter().map(|r| r.fps).collect();
        let mut p99: Vec<f64> = rows.iter().map(|r| r.p99).collect();
        let mut lv: Vec<f64> = rows.iter().map(|r| r.max_level as f64).collect();
        let med_fps = percentile(&mut fps, 0.5);
        println!(
            "| {n} | {:.1} / {:.1} | {:.1} / {:.1} | {:.0} / {:.0} | {} |",
            med_fps,
            fps[0],
            percentile(&mut p99.clone(), 0.5),
            percentile(&mut p99, 1.0),
            percentile(&mut lv.clone(), 0.5),
            percentile(&mut lv, 1.0),
            if med_fps < 27.0 { "yes" } else { "no" }
        );
    }
    Ok(())
}
