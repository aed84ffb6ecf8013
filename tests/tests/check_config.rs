//! What `--check-config` refuses and warns about, on both ends (the same
//! `validate` (pure) + `load_identity` (the pairing files) / `warnings` the
//! checked configs are built from), and through `rover-agent run
//! --check-config` itself.

use integration_tests::*;

#[test]
fn station_configs_that_can_never_work_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = pair_in(dir.path(), "rover-1");
    let other = pair_in(&dir.path().join("other"), "rover-1");
    station_config(&p).validate().unwrap();
    let cases: Vec<(&str, Box<dyn Fn(&mut ground_station::link::ServerConfig)>, &str)> = vec![
        ("1 MiB station_id", Box::new(|c| c.station_id = "x".repeat(1 << 20)), "station_id"),
        ("station cert from another pairing", Box::new(|c| c.tls.cert = other.station.cert.clone()), "not issued by this CA"),
        ("key of another certificate", Box::new(|c| c.tls.key = other.station.key.clone()), "does not belong"),
        ("rover certificate as the station's", Box::new(|c| {
            c.tls.cert = p.rover.cert.clone();
            c.tls.key = p.rover.key.clone();
        }), "not a station (server) certificate"),
        ("a leaf as the CA", Box::new(|c| c.tls.ca_cert = p.station.cert.clone()), "not a certificate authority"),
        ("no depth codec", Box::new(|c| c.session.codecs = vec![protocol::messages::CodecId::QuantizedPoints]), "no codec in common"),
        ("command_ttl_ms past the rovers' limit", Box::new(|c| c.session.command_ttl_ms = 1500), "max_command_ttl_ms"),
    ];
    for (what, change, needle) in cases {
        let mut c = station_config(&p);
        change(&mut c);
        let e = c.validate().and_then(|()| c.load_identity().map(drop)).err().unwrap_or_else(|| panic!("{what}: accepted")).to_string();
        assert!(e.contains(needle), "{what}: {e}");
        assert!(e.len() < 400, "{what}: error quotes too much ({} bytes)", e.len());
    }
    let mut c = station_config(&p);
    c.session.command_timeout_ms = 5000;
    c.validate().unwrap();
    assert!(c.warnings().iter().any(|w| w.contains("command_timeout_ms = 5000")), "{:?}", c.warnings());
    assert!(station_config(&p).warnings().is_empty(), "{:?}", station_config(&p).warnings());
}

#[test]
fn rover_configs_that_can_never_work_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = pair_in(dir.path(), "rover-1");
    let other = pair_in(&dir.path().join("other"), "rover-1");
    let addr = "127.0.0.1:4433".parse().unwrap();
    agent_config(&p, "rover-1", addr).validate().unwrap();
    let cases: Vec<(&str, Box<dyn Fn(&mut rover_agent::link::AgentConfig)>, &str)> = vec![
        ("rover_id not in the certificate", Box::new(|c| c.rover_id = "rover-2".into()), "not issued to rover_id \"rover-2\""),
        ("rover_id in another spelling", Box::new(|c| c.rover_id = "Rover-1".into()), "lowercase"),
        ("station port 0", Box::new(|c| c.station = "127.0.0.1:0".parse().unwrap()), "port 0"),
        ("unspecified station address", Box::new(|c| c.station = "0.0.0.0:4433".parse().unwrap()), "unspecified"),
        ("CA from another pairing", Box::new(|c| c.tls.ca_cert = other.rover.ca_cert.clone()), "not issued by this CA"),
        ("key of another certificate", Box::new(|c| c.tls.key = other.rover.key.clone()), "does not belong"),
        ("station certificate as the rover's", Box::new(|c| {
            c.tls.cert = p.station.cert.clone();
            c.tls.key = p.station.key.clone();
            c.rover_id = "station".into();
        }), "not a rover (client) certificate"),
        ("a leaf as the CA", Box::new(|c| c.tls.ca_cert = p.rover.cert.clone()), "not a certificate authority"),
    ];
    for (what, change, needle) in cases {
        let mut c = agent_config(&p, "rover-1", addr);
        change(&mut c);
        let e = c.validate().and_then(|()| c.load_identity().map(drop)).err().unwrap_or_else(|| panic!("{what}: accepted")).to_string();
        assert!(e.contains(needle), "{what}: {e}");
    }
    let mut c = agent_config(&p, "rover-1", addr);
    c.session.command_timeout_ms = 5000;
    c.session.max_command_ttl_ms = 5000;
    c.validate().unwrap();
    assert!(c.warnings().iter().any(|w| w.contains("command_timeout_ms = 5000")), "{:?}", c.warnings());
}

/// The binary prints the warning and still says OK; a broken pairing exits non-zero naming the file.
#[test]
fn rover_agent_check_config_prints_warnings_and_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = pair_in(dir.path(), "rover-1");
    let other = pair_in(&dir.path().join("other"), "rover-1");
    let bin = env!("CARGO_BIN_EXE_test-rover");
    let toml = write_rover_toml(dir.path(), &p, "rover-1", "127.0.0.1:4433".parse().unwrap());
    let mut text = std::fs::read_to_string(&toml).unwrap();
    text.push_str("[link.session]\ncommand_timeout_ms = 5000\nmax_command_ttl_ms = 5000\n");
    std::fs::write(&toml, &text).unwrap();
    let run = |t: &std::path::Path| {
        std::process::Command::new(bin).arg("--config").arg(t).args(["--camera", "synthetic", "--drive", "log", "-", "--check-config"]).output().unwrap()
    };
    let out = run(&toml);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("warning") && stdout.contains("command_timeout_ms = 5000") && stdout.contains("config OK"), "{stdout}");
    let bad = text.replace(&format!("{:?}", p.rover.key), &format!("{:?}", other.rover.key));
    std::fs::write(&toml, bad).unwrap();
    let out = run(&toml);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a key of another pairing passed");
    assert!(stderr.contains("rover.key") && stderr.contains("does not belong"), "{stderr}");
}
