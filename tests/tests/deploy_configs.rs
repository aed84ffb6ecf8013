//! The example configs in deploy/ parse, and the values they show are the
//! real defaults (so the documentation cannot drift from the code).

use std::path::Path;

use protocol::session::quic::TransportParams;
use protocol::session::{RoverSessionConfig, StationSessionConfig};

fn deploy(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy").join(name)
}

#[test]
fn station_toml_shows_the_defaults() {
    let path = deploy("station.toml");
    let c = ground_station::config::StationConfig::parse(&std::fs::read_to_string(&path).unwrap(), &path).unwrap().link;
    assert_eq!(c.transport, TransportParams::default());
    assert_eq!(c.session, StationSessionConfig::default());
    let d = ground_station::link::ServerConfig::new(c.tls.clone());
    assert_eq!((c.listen, c.max_rovers, c.handshake_timeout_ms, &c.station_id), (d.listen, d.max_rovers, d.handshake_timeout_ms, &d.station_id));
    assert_eq!((c.handshake_retry_above, c.max_handshakes), (d.handshake_retry_above, d.max_handshakes));
    assert!(c.tls.ca_cert.ends_with("pairing/ca.pem"));
}

#[test]
fn rover_toml_shows_the_defaults() {
    let path = deploy("rover.toml");
    let file = rover_agent::config::RoverConfig::parse(&std::fs::read_to_string(&path).unwrap(), &path).unwrap();
    assert_eq!(file.camera, rover_agent::config::CameraConfig::default());
    let c = file.link;
    assert_eq!(c.transport, TransportParams::default());
    assert_eq!(c.session, RoverSessionConfig::default());
    let d = rover_agent::link::AgentConfig::new(&c.rover_id, c.station, c.tls.clone());
    assert_eq!(c, d);
}
