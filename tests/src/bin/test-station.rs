//! A station process for the kill/freeze tests: the real link server
//! (`ground_station::link`) with the [`integration_tests::DecodeProcessor`].
//! Usage: `test-station STATION.toml`; prints `listening ADDR` when ready.
//! SIGTERM shuts the server down gracefully (connections closed), as `serve` does.

use std::io::Write;

fn main() -> anyhow::Result<()> {
    let path = std::env::args().nth(1).ok_or_else(|| anyhow::anyhow!("usage: test-station STATION.toml"))?;
    let (config, identity) = ground_station::config::StationConfig::load(std::path::Path::new(&path))?.into_parts();
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        let server = ground_station::link::Server::start_with(config.link, identity, integration_tests::decode_factory(Default::default())).await?;
        println!("listening {}", server.local_addr());
        std::io::stdout().flush()?;
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        term.recv().await;
        server.shutdown().await;
        anyhow::Ok(())
    })
}
