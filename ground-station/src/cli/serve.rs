//! `ground-station serve`: the link server with the detection pipeline and
//! planner for every rover that connects, and the dashboard.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use ground_station::config::StationConfig;
use ground_station::dashboard::Dashboard;
use ground_station::foxglove_bridge::{FoxgloveBridge, FoxgloveConfig};
use ground_station::detect_and_plan::DetectAndPlan;
use ground_station::link::{ProcessorFactory, Server};
use ground_station::processor::FrameProcessor;

/// Arguments of `ground-station serve`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Station config (TOML: a `[link]` table and an optional `[processor]` table;
    /// see deploy/station.toml).
    #[arg(long, default_value = "station.toml")]
    pub config: PathBuf,
    /// Validate the config (including that the TLS files load) and exit.
    #[arg(long)]
    pub check_config: bool,
    /// Log lines on stderr: `human` (colour only on a terminal) or `json` (one object per line).
    #[arg(long, default_value_t = link_io::logging::LogFormat::Human)]
    pub log_format: link_io::logging::LogFormat,
    /// Serve the dashboard here instead of `dashboard.listen` (off loopback,
    /// `dashboard.token_file` is needed).
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<SocketAddr>,
    /// No dashboard (and no /metrics).
    #[arg(long, conflicts_with = "dashboard")]
    pub no_dashboard: bool,
    /// Serve Foxglove's WebSocket protocol here instead of `foxglove.listen` (loopback only).
    #[arg(long, value_name = "ADDR")]
    pub foxglove: Option<SocketAddr>,
    /// No Foxglove server.
    #[arg(long, conflicts_with = "foxglove")]
    pub no_foxglove: bool,
    /// Record what the station saw and decided to a new MCAP file in DIR
    /// (Foxglove schemas; flushed every second, closed on exit).
    #[arg(long, value_name = "DIR")]
    pub record_mcap: Option<PathBuf>,
}

/// Runs `ground-station serve`.
pub fn run(args: Args) -> anyhow::Result<()> {
    link_io::logging::init(args.log_format);
    let mut checked = StationConfig::load(&args.config)?;
    if let Some(addr) = args.dashboard {
        checked = checked.with_dashboard_listen(addr).with_context(|| format!("--dashboard {addr}"))?;
    }
    let warnings = checked.warnings();
    if args.check_config {
        for w in &warnings {
            println!("{}: warning: {w}", args.config.display());
        }
        println!("{}: config OK", args.config.display());
        return Ok(());
    }
    for w in &warnings {
        tracing::warn!(config = %args.config.display(), "{w}");
    }
    let token = checked.dashboard_token().map(str::to_string);
    let (file, identity) = checked.into_parts();
    let dashboard_cfg = file.dashboard.clone();
    let foxglove_listen = match (args.foxglove, args.no_foxglove) {
        (_, true) => None,
        (Some(a), _) => {
            FoxgloveConfig { enabled: true, listen: a }.validate().with_context(|| format!("--foxglove {a}"))?;
            Some(a)
        }
        (None, false) => file.foxglove.enabled.then_some(file.foxglove.listen),
    };
    let with_dashboard = dashboard_cfg.enabled && !args.no_dashboard;
    let pcfg = file.processor;
    let factory: ProcessorFactory = Arc::new(move |hello| {
        tracing::info!(rover = %hello.rover_id, camera = %hello.camera_model, "new processor");
        Box::new(DetectAndPlan::new(pcfg).expect("validated at start")) as Box<dyn FrameProcessor>
    });
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    rt.block_on(async {
        // SIGTERM (systemctl stop) and SIGINT both close every connection first:
        // each rover then stops at once rather than at its watchdog. Installed
        // before anything starts, so a signal at any point after `listening` is handled.
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("installing signal handlers")?;
        let mut int = signal(SignalKind::interrupt()).context("installing signal handlers")?;
        let server = Server::start_with(file.link, identity, factory).await?;
        println!("listening {}", server.local_addr());
        let foxglove = if foxglove_listen.is_some() || args.record_mcap.is_some() {
            let b = FoxgloveBridge::start(foxglove_listen, args.record_mcap.as_deref()).await?;
            if let Some(port) = b.server_port() {
                println!("foxglove ws://{}:{port}", foxglove_listen.map_or_else(|| "127.0.0.1".to_string(), |a| a.ip().to_string()));
            }
            if let Some(p) = b.recording_path() {
                println!("recording {}", p.display());
            }
            server.live().add_sink(b.clone());
            Some(b)
        } else {
            None
        };
        let dashboard = if with_dashboard {
            let d = Dashboard::start(&dashboard_cfg, token, server.live().clone()).await?;
            println!("dashboard http://{}/", d.local_addr());
            Some(d)
        } else {
            None
        };
        // systemd (Type=notify): ready once everything listens; the watchdog is
        // pinged from this task while the accept loop runs, and the status says who is connected.
        let mut service = link_io::service::ServiceNotifier::from_env();
        service.ready(&format!("listening {}", server.local_addr()));
        let clock = link_io::MonotonicClock::new();
        let mut tick = tokio::time::interval(service.ping_interval().unwrap_or(Duration::from_secs(1)).min(Duration::from_secs(1)));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = int.recv() => break,
                _ = term.recv() => break,
                _ = tick.tick() => {
                    if server.is_accepting() {
                        service.watchdog(clock.now_us());
                    }
                    let rovers: Vec<String> = server.live().snapshot().rovers.into_iter().filter(|r| r.connected).map(|r| r.id).collect();
                    service.status(&format!("listening {}; rovers connected: {}", server.local_addr(), if rovers.is_empty() { "none".into() } else { rovers.join(", ") }));
                }
            }
        }
        service.stopping();
        tracing::info!("shutting down");
        server.shutdown().await;
        if let Some(d) = dashboard {
            d.shutdown().await;
        }
        if let Some(b) = foxglove {
            b.shutdown().await?;
        }
        anyhow::Ok(())
    })
}
