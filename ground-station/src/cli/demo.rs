//! `ground-station demo`.

/// Arguments of `ground-station demo`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `ground-station demo`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`demo` is not built yet")
}
