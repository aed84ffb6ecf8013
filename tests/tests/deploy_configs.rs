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
    let file = ground_station::config::StationConfig::parse(&std::fs::read_to_string(&path).unwrap(), &path).unwrap();
    assert_eq!(file.dashboard, ground_station::dashboard::DashboardConfig::default());
    assert_eq!(file.foxglove, ground_station::foxglove_bridge::FoxgloveConfig::default());
    let c = file.link;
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

/// The commented `[processor]` example in station.toml, uncommented, parses and
/// shows the real defaults of the keys it names.
#[test]
fn station_toml_processor_example_shows_the_defaults() {
    let text = std::fs::read_to_string(deploy("station.toml")).unwrap();
    let start = text.find("# [processor]\n").expect("the [processor] example");
    let example: String = text[start..]
        .lines()
        .take_while(|l| l.starts_with('#'))
        .map(|l| l.trim_start_matches('#').trim())
        .filter(|l| l.starts_with('[') || l.split_once(" = ").is_some_and(|(k, _)| k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')))
        .map(|l| format!("{l}\n"))
        .collect();
    let table: toml::Table = toml::from_str(&example).unwrap_or_else(|e| panic!("{example}\n{e}"));
    let c: ground_station::detect_and_plan::DetectAndPlanConfig = table["processor"].clone().try_into().unwrap();
    assert_eq!(c, ground_station::detect_and_plan::DetectAndPlanConfig::default(), "{example}");
    assert!(example.contains("ground = \"zones\"") && example.contains("margin_m"), "{example}");
}
