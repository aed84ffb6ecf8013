//! `ground-station serve`: the link server with the detection pipeline and
//! planner for every rover that connects.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;

use ground_station::config::StationConfig;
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
}

/// Runs `ground-station serve`.
pub fn run(args: Args) -> anyhow::Result<()> {
    link_io::logging::init(args.log_format);
    let checked = StationConfig::load(&args.config)?;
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
    let (file, identity) = checked.into_parts();
    let pcfg = file.processor;
    let factory: ProcessorFactory = Arc::new(move |hello| {
        tracing::info!(rover = %hello.rover_id, camera = %hello.camera_model, "new processor");
        Box::new(DetectAndPlan::new(pcfg).expect("validated at start")) as Box<dyn FrameProcessor>
    });
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    rt.block_on(async {
        let server = Server::start_with(file.link, identity, factory).await?;
        println!("listening {}", server.local_addr());
        // SIGTERM (systemctl stop) and SIGINT both close every connection first:
        // each rover then stops at once rather than at its watchdog.
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).context("installing signal handlers")?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r.context("waiting for Ctrl-C")?,
            _ = term.recv() => {}
        }
        tracing::info!("shutting down");
        server.shutdown().await;
        anyhow::Ok(())
    })
}
