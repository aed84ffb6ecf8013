//! `rover-agent calibrate-mount`, the real binary, on recordings of the
//! simulator's D435 (its noise and holes on) standing on flat floor with
//! known mounts: the fitted height, pitch and roll are the mount's, and
//! `--write` puts them into a rover.toml, keeping the rest of it.

use std::path::{Path, PathBuf};
use std::process::Command;

use integration_tests::workspace_bin;
use protocol::camera::Extrinsics;
use rover_agent::recording::{RecordingWriter, SyncPolicy};
use rover_agent::source::sim::SimCamera;
use rover_agent::source::FrameSource;
use rover_sim::world::World;
use rover_sim::{SharedSim, Sim, SimCameraConfig, SimConfig, SimTiming};

/// 20 frames of open floor from a rover standing still with the camera at `mount`.
fn record_floor(dir: &Path, name: &str, mount: Extrinsics) -> PathBuf {
    let world_file = dir.join("flat.toml");
    std::fs::write(&world_file, "name = 'flat'\n[start]\nx = 0\ny = 0\n[goal]\nx = 20\ny = 0\n").unwrap();
    let cfg = SimConfig {
        camera: SimCameraConfig { width: 424, height: 240, fps: 15.0, extrinsics: mount, ..Default::default() },
        timing: SimTiming { lockstep: false, realtime: false, ..Default::default() },
        ..Default::default()
    };
    let mut cam = SimCamera::new(SharedSim::new(Sim::new(World::load(&world_file).unwrap(), cfg).unwrap()));
    let path = dir.join(name);
    let mut w = RecordingWriter::create(&path, &cam.info(), protocol::messages::CodecId::DepthLossless, SyncPolicy { every_frames: 100 }).unwrap();
    for _ in 0..20 {
        w.append(&cam.next_frame().unwrap().unwrap()).unwrap();
    }
    w.finish().unwrap();
    path
}

fn calibrate(file: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(workspace_bin("rover-agent")).args(["calibrate-mount", "--json", "--source"]).arg(format!("replay:{}", file.display())).args(extra).output().unwrap()
}

#[test]
fn the_fitted_mount_is_the_one_the_frames_were_seen_from() {
    let dir = tempfile::tempdir().unwrap();
    for (i, (h, pitch, roll)) in [(0.25f32, 10.0f32, 0.0f32), (0.40, 22.0, 2.0), (0.60, 35.0, -3.0)].into_iter().enumerate() {
        let mount = Extrinsics { height_m: h, pitch_rad: pitch.to_radians(), roll_rad: roll.to_radians(), ..Extrinsics::default() };
        let file = record_floor(dir.path(), &format!("floor-{i}.rvrcap"), mount);
        let out = calibrate(&file, &[]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let e = &v["estimate"];
        let got = |k: &str| e[k].as_f64().unwrap() as f32;
        eprintln!("mount h {h} pitch {pitch} roll {roll}: {e}");
        assert_eq!(e["frames"], 20, "{v}");
        assert!((got("height_m") - h).abs() < 0.01, "height {h}: {v}");
        assert!((got("pitch_deg") - pitch).abs() < 0.5, "pitch {pitch}: {v}");
        assert!((got("roll_deg") - roll).abs() < 0.5, "roll {roll}: {v}");
        assert!(got("height_sigma_m") < 0.005 && got("pitch_sigma_deg") < 0.3, "uncertainty: {v}");
    }
}

#[test]
fn write_puts_the_mount_into_rover_toml_and_keeps_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let mount = Extrinsics { height_m: 0.33, pitch_rad: 18f32.to_radians(), roll_rad: 0.0, ..Extrinsics::default() };
    let file = record_floor(dir.path(), "floor.rvrcap", mount);
    let toml = dir.path().join("rover.toml");
    let original = "# my rover\n[link]\nrover_id = \"rover-1\"\nstation = \"10.0.0.2:4433\"\n[link.tls]\nca_cert = \"ca.pem\"\ncert = \"rover.pem\"\nkey = \"rover.key\"\n\n[camera.mount]\nx_m = 0.12 # measured with a tape\n";
    std::fs::write(&toml, original).unwrap();
    let out = calibrate(&file, &["--write", toml.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&toml).unwrap();
    assert!(text.starts_with("# my rover\n") && text.contains("x_m = 0.12 # measured with a tape"), "{text}");
    let c = rover_agent::config::RoverConfig::parse(&text, &toml).unwrap();
    let m = c.camera.mount;
    assert!((m.z_m - 0.33).abs() < 0.01 && (m.pitch_deg - 18.0).abs() < 0.5 && m.roll_deg.abs() < 0.5 && m.x_m == 0.12, "{m:?}");
    // A file that is not a rover.toml is named and left as it was.
    let bad = dir.path().join("notes.toml");
    std::fs::write(&bad, "[camera]\nsourc = 1\n").unwrap();
    let out = calibrate(&file, &["--write", bad.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("notes.toml"));
    assert_eq!(std::fs::read_to_string(&bad).unwrap(), "[camera]\nsourc = 1\n");
}

/// The realsense source on a librealsense recording of flat floor (written by
/// scripts/make-realsense-recording.py --floor, through pyrealsense2's recorder):
/// the mount it was made with comes back. The rover.toml given with `--config`
/// turns librealsense's post-processing off, as the recording is raw depth.
#[test]
fn fits_a_librealsense_floor_recording_through_the_realsense_source() {
    let (Ok(file), Ok(json)) = (std::env::var("ROVER_REALSENSE_FLOOR_RECORDING"), std::env::var("ROVER_REALSENSE_FLOOR_RECORDING_JSON")) else {
        assert!(std::env::var("CI").is_err(), "no floor recording on CI (scripts/test.sh sources target/realsense/env.sh)");
        eprintln!("skipped: ROVER_REALSENSE_FLOOR_RECORDING unset (source target/realsense/env.sh)");
        return;
    };
    let truth: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let toml = dir.path().join("rover.toml");
    std::fs::write(
        &toml,
        "[link]\nrover_id = \"rover-1\"\nstation = \"10.0.0.2:4433\"\n[link.tls]\nca_cert = \"ca.pem\"\ncert = \"rover.pem\"\nkey = \"rover.key\"\n\n\
         [camera.realsense.post]\ndecimation = false\nspatial = false\ntemporal = false\nhole_filling = false\n",
    )
    .unwrap();
    let out = Command::new(workspace_bin("rover-agent"))
        .args(["calibrate-mount", "--json", "--frames", "15", "--source"])
        .arg(format!("realsense:{file}"))
        .arg("--config")
        .arg(&toml)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if stderr.contains("no realsense support") {
        assert!(std::env::var("CI").is_err(), "rover-agent built without realsense on CI: {stderr}");
        eprintln!("skipped: rover-agent built without the realsense feature");
        return;
    }
    assert!(out.status.success(), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let e = &v["estimate"];
    let got = |k: &str| e[k].as_f64().unwrap();
    let want = |k: &str| truth[k].as_f64().unwrap();
    eprintln!("recorded {truth}\nfitted {e}");
    assert!(e["frames"].as_u64().unwrap() >= 10, "{v}");
    assert!((got("height_m") - want("height_m")).abs() < 0.005, "height: {v}");
    assert!((got("pitch_deg") - want("pitch_deg")).abs() < 0.3, "pitch: {v}");
    assert!((got("roll_deg") - want("roll_deg")).abs() < 0.3, "roll: {v}");
}
