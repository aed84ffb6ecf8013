//! `rover-agent run`.

/// Arguments of `rover-agent run`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `rover-agent run`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`run` is not built yet")
}
