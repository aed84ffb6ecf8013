//! `ground-station serve`: the link server with the detection pipeline and
//! planner for every rover that connects.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;

use crate::detect_and_plan::{DetectAndPlan, DetectAndPlanConfig};
use crate::link::{ProcessorFactory, Server, ServerConfig};
use crate::processor::FrameProcessor;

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
}

/// The whole station config file.
#[derive(Debug, Clone)]
pub struct StationFile {
    pub link: ServerConfig,
    pub processor: DetectAndPlanConfig,
}

/// Reads and validates a station config file.
pub fn load(path: &Path) -> anyhow::Result<StationFile> {
    let link = crate::link::load_config(path)?;
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    let table: toml::Table = toml::from_str(&text).with_context(|| path.display().to_string())?;
    for key in table.keys() {
        anyhow::ensure!(key == "link" || key == "processor", "{}: unknown table [{key}] (expected [link], [processor])", path.display());
    }
    let processor: DetectAndPlanConfig = match table.get("processor") {
        Some(v) => v.clone().try_into().with_context(|| format!("{}: [processor]", path.display()))?,
        None => DetectAndPlanConfig::default(),
    };
    link.validate().with_context(|| format!("{}: [link]", path.display()))?;
    processor.validate().with_context(|| format!("{}: [processor]", path.display()))?;
    Ok(StationFile { link, processor })
}

/// Runs `ground-station serve`.
pub fn run(args: Args) -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let file = load(&args.config)?;
    let warnings = file.link.warnings();
    if args.check_config {
        for w in &warnings {
            println!("{}: warning: [link].{w}", args.config.display());
        }
        println!("{}: config OK", args.config.display());
        return Ok(());
    }
    for w in &warnings {
        tracing::warn!(config = %args.config.display(), "[link].{w}");
    }
    let pcfg = file.processor;
    let factory: ProcessorFactory = Arc::new(move |hello| {
        tracing::info!(rover = %hello.rover_id, camera = %hello.camera_model, "new processor");
        Box::new(DetectAndPlan::new(pcfg).expect("validated at start")) as Box<dyn FrameProcessor>
    });
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    rt.block_on(async {
        let server = Server::start(file.link, factory).await?;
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
