//! `ground-station detect`.

/// Arguments of `ground-station detect`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `ground-station detect`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`detect` is not built yet")
}
