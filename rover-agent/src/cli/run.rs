//! `rover-agent run`: stream frames to the station and drive on its commands
//! (the program itself is `rover_agent::runner`; this adds logging and output).

use rover_agent::runner::{self, RunOptions};

/// Runs `rover-agent run`.
pub fn run(opts: RunOptions) -> anyhow::Result<()> {
    link_io::logging::init(opts.log_format);
    let prepared = runner::prepare(&opts)?;
    if opts.check_config {
        println!("{}", prepared.check_report(&opts.config));
        return Ok(());
    }
    for w in &prepared.checked.warnings() {
        tracing::warn!(config = %opts.config.display(), "{w}");
    }
    let summary = runner::run(prepared)?;
    eprintln!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
