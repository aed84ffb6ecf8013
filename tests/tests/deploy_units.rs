//! The systemd units in deploy/ pass `systemd-analyze verify` (pointed at the
//! binaries this build made) and its offline security review at "OK" or
//! better; the agent's unit stops the motors however the agent ends; the
//! udev rules name the D4xx cameras and start the agent.

use std::path::Path;
use std::process::Command;

use integration_tests::workspace_bin;

fn deploy(name: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy").join(name)).unwrap()
}

#[test]
fn units_verify_and_are_hardened() {
    if Command::new("systemd-analyze").arg("--version").output().is_err() {
        assert!(std::env::var("CI").is_err(), "systemd-analyze is missing on CI (.ci/run installs systemd)");
        eprintln!("skipped: no systemd-analyze");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for (unit, bin) in [("rover-agent.service", "rover-agent"), ("ground-station.service", "ground-station")] {
        let text = deploy(unit).replace(&format!("/usr/bin/{bin} "), &format!("{} ", workspace_bin(bin).display()));
        let path = dir.path().join(unit);
        std::fs::write(&path, text).unwrap();
        let out = Command::new("systemd-analyze").args(["verify", "--man=no"]).arg(&path).output().unwrap();
        assert!(out.status.success() && out.stderr.is_empty(), "{unit}: {}", String::from_utf8_lossy(&out.stderr));
        // Exposure 5.0 or lower ("OK" in systemd's words).
        let out = Command::new("systemd-analyze").args(["security", "--offline=yes", "--threshold=50", "--no-pager"]).arg(&path).output().unwrap();
        let report = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{unit}: exposure above 5.0:\n{}", report.lines().last().unwrap_or(""));
    }
}

#[test]
fn the_agent_unit_stops_the_motors_and_the_camera_starts_it() {
    let unit = deploy("rover-agent.service");
    assert!(unit.contains("ExecStopPost=/bin/sh -c 'printf \"V 0.000 0.000 0\\n\" > /dev/ttyACM0"), "no motor stop after the agent ends");
    assert!(unit.contains("KillSignal=SIGTERM") && unit.contains("Restart=always"));
    for key in ["DevicePolicy=closed", "ProtectSystem=strict", "NoNewPrivileges=yes", "User=rover-agent", "Type=notify", "WatchdogSec=2"] {
        assert!(unit.lines().any(|l| l == key), "rover-agent.service lacks {key}");
    }
    let rules = deploy("99-rover.rules");
    let camera = rules.lines().find(|l| l.starts_with("SUBSYSTEM==\"usb\"")).expect("a USB camera rule");
    for want in ["ATTRS{idVendor}==\"8086\"", "0b07", "ENV{SYSTEMD_WANTS}+=\"rover-agent.service\"", "TAG+=\"systemd\""] {
        assert!(camera.contains(want), "camera rule lacks {want}: {camera}");
    }
    assert!(rules.lines().any(|l| l.starts_with("SUBSYSTEM==\"tty\"") && l.contains("GROUP=\"dialout\"")), "no serial-port rule");
}
