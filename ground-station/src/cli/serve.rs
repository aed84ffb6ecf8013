//! `ground-station serve`.

/// Arguments of `ground-station serve`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `ground-station serve`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`serve` is not built yet")
}
