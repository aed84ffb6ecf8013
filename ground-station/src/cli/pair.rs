//! `ground-station pair`.

/// Arguments of `ground-station pair`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `ground-station pair`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`pair` is not built yet")
}
