//! `rover-agent codec`.

/// Arguments of `rover-agent codec`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `rover-agent codec`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`codec` is not built yet")
}
