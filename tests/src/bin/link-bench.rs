//! Link benchmark: streams synthetic D435-like frames (848×480 @ 30 fps by
//! default) from the real agent to the real station over QUIC on loopback,
//! directly and through the impairment relay, and prints per-frame latency.
//! The frames (30 distinct ones, cycled) are rendered before the run, so the
//! synthetic camera's CPU time does not compete with the link on this machine.
//!
//! `cargo run --release -p integration-tests --bin link-bench -- [--seconds N]
//!  [--width W --height H] [--processor decode|detect]
//!  [--transport datagrams|stream|both] [--congestion delivery_rate|bbr|cubic|new_reno|all]
//!  [--loss-tolerance X] [--udp-buffer-kib N] [--only SUBSTRING] [--dump FILE]`
//!
//! `--dump FILE` appends every processed frame's record (JSON lines, tagged
//! with the scenario) for a closer look at the tail.
//!
//! `--transport both` and `--congestion all` run every scenario with each
//! choice in turn, so they are compared on the same machine in the same run.
//!
//! Scenarios: clean loopback; 5 % loss + 20 ± 10 ms each way; 5 % bursty loss
//! (Gilbert–Elliott, bursts of ~5 packets) + 20 ± 10 ms; the independent-loss
//! link capped at 20 Mbit/s; and that cap with degradation disabled (one level),
//! to show what the degradation buys.
//!
//! The floor: through the relay, the p99 of the delay it added to each packet,
//! one way each (frames up, commands down). Capture→command crosses the link
//! once (up: a frame is complete only when its last needed packet is through,
//! so every frame pays about the relay's worst delay), capture→applied twice;
//! the table gives each p99's distance to its floor (up, and up + down).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use ground_station::link::{ProcessorFactory, Server, ServerEvent};
use ground_station::processor::FrameProcessor;
use integration_tests::relay::{Impairment, Relay};
use integration_tests::*;
use rover_agent::drive::log::LogDrive;
use protocol::session::quic::Congestion;
use rover_agent::link::{run_agent, FrameTransport};

/// Streams synthetic D435-like frames from the real agent to the real station
/// over QUIC on loopback, directly and through the impairment relay, and
/// prints per-frame latency per scenario.
#[derive(clap::Parser, Debug)]
#[command(name = "link-bench")]
struct Opts {
    /// Seconds per scenario (> 0).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    #[arg(long, default_value_t = 848)]
    width: u32,
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// The station's processor: decode only, or the whole detection pipeline and planner.
    #[arg(long, value_enum, default_value_t = ProcessorKind::Decode)]
    processor: ProcessorKind,
    /// How frames travel; `both` runs every scenario with each.
    #[arg(long, value_enum, default_value_t = TransportChoice::Datagrams)]
    transport: TransportChoice,
    /// Congestion controller; `all` runs every scenario with each.
    #[arg(long, value_enum, default_value_t = CongestionChoice::DeliveryRate)]
    congestion: CongestionChoice,
    /// Run only the scenarios whose name contains this.
    #[arg(long)]
    only: Option<String>,
    /// The agent's `transport.loss_tolerance`.
    #[arg(long)]
    loss_tolerance: Option<f64>,
    /// UDP socket buffers of both ends (KiB).
    #[arg(long)]
    udp_buffer_kib: Option<u64>,
    /// Append every processed frame's record (JSON lines, tagged with the scenario).
    #[arg(long)]
    dump: Option<std::path::PathBuf>,
    /// Recovery shards sized for independent losses (the agent's `fec.plan_for_bursts = false`).
    #[arg(long)]
    fec_independent: bool,
    /// The relay's own UDP receive buffers (KiB); 0 leaves the kernel's default.
    #[arg(long, default_value_t = 4096)]
    relay_buffer_kib: usize,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum ProcessorKind {
    Decode,
    Detect,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum TransportChoice {
    Datagrams,
    Stream,
    Both,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum CongestionChoice {
    #[value(name = "delivery_rate")]
    DeliveryRate,
    Bbr,
    Cubic,
    #[value(name = "new_reno")]
    NewReno,
    All,
}

impl Opts {
    fn detect(&self) -> bool {
        self.processor == ProcessorKind::Detect
    }
    fn transports(&self) -> Vec<FrameTransport> {
        match self.transport {
            TransportChoice::Datagrams => vec![FrameTransport::Datagrams],
            TransportChoice::Stream => vec![FrameTransport::Stream],
            TransportChoice::Both => vec![FrameTransport::Datagrams, FrameTransport::Stream],
        }
    }
    fn congestions(&self) -> Vec<Congestion> {
        match self.congestion {
            CongestionChoice::DeliveryRate => vec![Congestion::DeliveryRate],
            CongestionChoice::Bbr => vec![Congestion::Bbr],
            CongestionChoice::Cubic => vec![Congestion::Cubic],
            CongestionChoice::NewReno => vec![Congestion::NewReno],
            CongestionChoice::All => vec![Congestion::DeliveryRate, Congestion::Bbr, Congestion::Cubic, Congestion::NewReno],
        }
    }
}

fn parse() -> anyhow::Result<Opts> {
    let o = <Opts as clap::Parser>::parse();
    anyhow::ensure!(o.seconds.is_finite() && o.seconds > 0.0, "--seconds {}: must be > 0", o.seconds);
    Ok(o)
}

struct Row {
    name: &'static str,
    transport: FrameTransport,
    congestion: Congestion,
    captured: u64,
    processed: usize,
    skipped: usize,
    /// Datagram frames the station never completed, and those FEC recovered.
    incomplete: u64,
    recovered: u64,
    /// Datagrams this host's kernel dropped for a full receive buffer during the scenario.
    kernel_drops: Option<u64>,
    fps: f64,
    dropped: u64,
    reset: u64,
    sent_p50: f64,
    sent_p99: f64,
    rx_p50: f64,
    rx_p99: f64,
    cmd_p50: f64,
    cmd_p99: f64,
    applied_p50: f64,
    applied_p99: f64,
    max_age: f64,
    max_age_at_start: f64,
    mean_kib: f64,
    level: (usize, usize),
    /// The relay's added one-way delay p99 (up, down), ms; None on loopback.
    floor: Option<(f64, f64)>,
}

async fn scenario(
    name: &'static str,
    o: &Opts,
    imp: Option<Impairment>,
    degrade: bool,
    transport: FrameTransport,
    congestion: Congestion,
) -> anyhow::Result<Row> {
    let dir = tempfile::tempdir()?;
    let paired = pair_in(dir.path(), "bench-rover");
    let factory: ProcessorFactory = if o.detect() {
        Arc::new(|_h| {
            Box::new(
                ground_station::detect_and_plan::DetectAndPlan::new(Default::default())
                    .expect("default config"),
            ) as Box<dyn FrameProcessor>
        })
    } else {
        decode_factory(Duration::ZERO)
    };
    // Both ends get the same transport settings.
    let tune = |t: &mut protocol::session::quic::TransportParams| {
        t.congestion = congestion;
        if let Some(x) = o.loss_tolerance {
            t.loss_tolerance = x;
        }
        if let Some(b) = o.udp_buffer_kib {
            t.udp_buffer_kib = b;
        }
    };
    let mut station = station_config(&paired);
    tune(&mut station.transport);
    let server = Server::start(station, factory).await?;
    let relay = match imp {
        Some(i) => {
            let buffer = (o.relay_buffer_kib > 0).then_some(o.relay_buffer_kib * 1024);
            Some(Relay::start_with_socket_buffers(server.local_addr(), i, i, 1, buffer).await?)
        }
        None => None,
    };
    let target = relay
        .as_ref()
        .map_or(server.local_addr(), |r| r.local_addr());
    let mut cfg = agent_config(&paired, "bench-rover", target);
    cfg.frame_transport = transport;
    cfg.fec.plan_for_bursts = !o.fec_independent;
    tune(&mut cfg.transport);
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
                            rec.lock().unwrap().1.push(
                                l.command_applied_us.saturating_sub(l.capture_us) as f64 / 1000.0,
                            );
                        }
                    }
                }
                Ok(_) => {}
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(_) => return,
            }
        }
    });
    let drops_before = udp_receive_buffer_errors();
    let frames = (o.seconds * 30.0) as u64;
    let drive = Box::new(LogDrive::open(&dir.path().join("drive.jsonl"))?);
    let summary = run_agent(
        cfg,
        prerendered(o.width, o.height, 30.0, frames, 30),
        drive,
        std::future::pending(),
    )
    .await?;
    let floor = relay.as_ref().map(|r| r.added_delay_ms(0.99));
    let kernel_drops = udp_receive_buffer_errors().zip(drops_before).map(|(a, b)| a.saturating_sub(b));
    let (incomplete, recovered) = {
        use std::sync::atomic::Ordering::Relaxed;
        let st = server.stats();
        (st.frames_incomplete.load(Relaxed), st.frames_recovered.load(Relaxed))
    };
    server.shutdown().await;
    collector.abort();
    let (recs, mut applied, skipped) = std::mem::take(&mut *records.lock().unwrap());
    if let Some(path) = &o.dump {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
        for r in &recs {
            writeln!(f, "{}", serde_json::json!({ "scenario": name, "transport": format!("{transport:?}"), "record": r }))?;
        }
    }
    let mut sent: Vec<f64> = recs.iter().map(|r| r.capture_to_sent_ms).collect();
    let mut rx: Vec<f64> = recs.iter().filter_map(|r| r.capture_to_received_ms).collect();
    let mut cmd: Vec<f64> = recs
        .iter()
        .filter_map(|r| r.capture_to_command_ms)
        .collect();
    let max_age = cmd.iter().cloned().fold(0.0, f64::max);
    // How old a frame was when the processor took it (what the station's frame-age limit judges).
    let max_age_at_start = recs.iter().filter_map(|r| r.capture_to_command_ms.map(|c| c - r.processing_ms)).fold(0.0, f64::max);
    let mean_kib = recs.iter().map(|r| r.payload_bytes as f64).sum::<f64>()
        / recs.len().max(1) as f64
        / 1024.0;
    Ok(Row {
        name,
        transport,
        congestion,
        captured: summary.frames_captured,
        processed: recs.len(),
        skipped,
        incomplete,
        recovered,
        kernel_drops,
        fps: recs.len() as f64 / o.seconds,
        dropped: summary.frames_dropped,
        reset: summary.frames_reset,
        sent_p50: percentile(&mut sent, 0.5),
        sent_p99: percentile(&mut sent, 0.99),
        rx_p50: percentile(&mut rx, 0.5),
        rx_p99: percentile(&mut rx, 0.99),
        cmd_p50: percentile(&mut cmd, 0.5),
        cmd_p99: percentile(&mut cmd, 0.99),
        applied_p50: percentile(&mut applied, 0.5),
        applied_p99: percentile(&mut applied, 0.99),
        max_age,
        max_age_at_start,
        mean_kib,
        level: (summary.final_level, summary.max_level),
        floor,
    })
}

/// This host's count of UDP datagrams dropped for a full socket receive
/// buffer (`RcvbufErrors` in Linux's /proc/net/snmp; None elsewhere). The
/// relay, the agent and the station all run here, so any drop is the bench's
/// own, not the emulated link's: it should stay 0.
fn udp_receive_buffer_errors() -> Option<u64> {
    let snmp = std::fs::read_to_string("/proc/net/snmp").ok()?;
    let mut lines = snmp.lines().filter(|l| l.starts_with("Udp:"));
    let (names, values) = (lines.next()?, lines.next()?);
    let at = names.split_whitespace().position(|n| n == "RcvbufErrors")?;
    values.split_whitespace().nth(at)?.parse().ok()
}

fn main() -> anyhow::Result<()> {
    let o = parse()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let capped = Impairment {
        rate_bps: Some(20_000_000),
        queue_ms: 50,
        ..Impairment::lossy_wifi()
    };
    let runs: [(&'static str, Option<Impairment>, bool); 5] = [
        ("loopback", None, true),
        ("5% loss, 20±10 ms", Some(Impairment::lossy_wifi()), true),
        ("5% bursty loss, 20±10 ms", Some(Impairment::bursty_wifi()), true),
        ("+ 20 Mbit/s cap", Some(capped), true),
        ("20 Mbit/s, no degrade", Some(capped), false),
    ];
    println!(
        "{}×{} @ 30 fps, {} s per scenario, processor: {}",
        o.width,
        o.height,
        o.seconds,
        if o.detect() {
            "detect-and-plan"
        } else {
            "decode only"
        }
    );
    println!("| scenario | frames as | congestion | captured | processed | skipped at station | incomplete / FEC-recovered at station | kernel UDP drops | fps | dropped | reset | capture→sent p50 / p99 ms | capture→received p50 / p99 ms | capture→cmd p50 / p99 ms | floor: relay one-way p99 up / down ms | cmd p99 above up | capture→applied p50 / p99 ms | applied p99 above up + down | max age at processing start / at command ms | mean KiB/frame | level end/max |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (name, imp, degrade) in runs {
        if o.only.as_ref().is_some_and(|f| !name.contains(f.as_str())) {
            continue;
        }
        let (transports, congestions) = (o.transports(), o.congestions());
        for (&t, &c) in transports.iter().flat_map(|t| congestions.iter().map(move |c| (t, c))) {
            let r = rt.block_on(scenario(name, &o, imp, degrade, t, c))?;
            let transport = match r.transport {
                FrameTransport::Datagrams => "datagrams+FEC",
                FrameTransport::Stream => "streams",
            };
            // Loopback's floor is the machine's own (no relay): 0 added.
            let (up, down) = r.floor.unwrap_or((0.0, 0.0));
            println!(
            "| {} | {} | {:?} | {} | {} | {} | {} / {} | {} | {:.1} | {} | {} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} | {:.1} / {:.1} | {:.1} | {:.1} / {:.1} | {:.0} | {}/{} |",
            r.name, transport, r.congestion, r.captured, r.processed, r.skipped, r.incomplete, r.recovered, r.kernel_drops.map_or("–".to_string(), |d| d.to_string()), r.fps, r.dropped, r.reset, r.sent_p50, r.sent_p99, r.rx_p50, r.rx_p99, r.cmd_p50, r.cmd_p99,
            up, down, r.cmd_p99 - up, r.applied_p50, r.applied_p99, r.applied_p99 - (up + down),
            r.max_age_at_start, r.max_age, r.mean_kib, r.level.0, r.level.1
        );
        }
    }
    Ok(())
}
