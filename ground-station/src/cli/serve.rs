//! `ground-station serve`: the link server with the detection pipeline and
//! planner for every rover that connects, and the dashboard.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;

use ground_station::config::StationConfig;
use ground_station::dashboard::Dashboard;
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
    let with_dashboard = dashboard_cfg.enabled && !args.no_dashboard;
    let pcfg = file.processor;
    let factory: ProcessorFactory = Arc::new(move |hello| {
        tracing::info!(rover = %hello.rover_id, camera = %hello.camera_model, "new processor");
        Box::new(DetectAndPlan::new(pcfg).expect("validated at start")) as Box<dyn FrameProcessor>
    });
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    rt.block_on(async {
        let server = Server::start_with(file.link, identity, factory).await?;
        println!("listening {}", server.local_addr());
        let dashboard = if with_dashboard {
            let d = Dashboard::start(&dashboard_cfg, token, server.live().clone()).await?;
            println!("dashboard http://{}/", d.local_addr());
            Some(d)
        } else {
            None
        };
        // SIGTERM (systemctl stop) and SIGINT both close every connection first:
        // each rover then stops at once rather than at its watchdog.
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).context("installing signal handlers")?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r.context("waiting for Ctrl-C")?,
            _ = term.recv() => {}
        }
        tracing::info!("shutting down");
        server.shutdown().await;
        if let Some(d) = dashboard {
            d.shutdown().await;
        }
        anyhow::Ok(())
    })
}
