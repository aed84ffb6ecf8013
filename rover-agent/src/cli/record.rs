//! `rover-agent record`.

/// Arguments of `rover-agent record`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `rover-agent record`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`record` is not built yet")
}
