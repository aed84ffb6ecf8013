//! `rover-agent info`.

/// Arguments of `rover-agent info`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `rover-agent info`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`info` is not built yet")
}
