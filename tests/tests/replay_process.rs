//! The real `ground-station replay` binary on capture files written by the
//! rover's own recorder: a simulated pedestrian walking at a still rover
//! (frames with odometry), replayed to JSON lines (the same on every run),
//! to MCAP (with the odometry transform), and a damaged file and a file that
//! is not a recording, each named in the error.

use std::path::{Path, PathBuf};
use std::process::Command;

use integration_tests::workspace_bin;
use rover_agent::recording::{RecordingWriter, SyncPolicy};
use rover_agent::source::sim::SimCamera;
use rover_agent::source::FrameSource;
use rover_sim::world::World;
use rover_sim::{SharedSim, Sim, SimCameraConfig, SimConfig, SimTiming};

const FRAMES: u64 = 120;

/// `FRAMES` frames of a pedestrian walking head-on at a rover standing at its start.
fn record_pedestrian(dir: &Path) -> PathBuf {
    let path = dir.join("pedestrian.rvrcap");
    let cfg = SimConfig {
        camera: SimCameraConfig { width: 424, height: 240, fps: 15.0, ..Default::default() },
        timing: SimTiming { lockstep: false, realtime: false, ..Default::default() },
        ..Default::default()
    };
    let sim = SharedSim::new(Sim::new(World::bundled("pedestrian_head_on").unwrap(), cfg).unwrap());
    let mut cam = SimCamera::new(sim);
    let mut w = RecordingWriter::create(&path, &cam.info(), protocol::messages::CodecId::DepthLossless, SyncPolicy { every_frames: 100 }).unwrap();
    for _ in 0..FRAMES {
        let f = cam.next_frame().unwrap().expect("the sim runs on");
        assert!(f.odometry.is_some());
        w.append(&f).unwrap();
    }
    w.finish().unwrap();
    path
}

fn replay(args: &[&str], file: &Path) -> std::process::Output {
    Command::new(workspace_bin("ground-station")).arg("replay").args(args).arg(file).output().unwrap()
}

fn json_lines(out: &std::process::Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"))).collect()
}

/// The lines without their timings (the only part that changes run to run).
fn without_times(mut v: Vec<serde_json::Value>) -> Vec<serde_json::Value> {
    for l in &mut v {
        l.as_object_mut().unwrap().remove("stage_ms");
    }
    v
}

#[test]
fn a_recording_replays_to_the_same_lines_every_run_and_to_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let file = record_pedestrian(dir.path());
    let out = replay(&[], &file);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines = json_lines(&out);
    assert_eq!(lines.len() as u64, FRAMES);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["sequence"], i as u64);
        assert!(l["command"]["reason"].is_string() && l["stage_ms"]["total"].as_f64().is_some(), "{l}");
        assert_eq!(l["ground"], "zones", "the default ground method");
    }
    // The pedestrian is seen, and tracked: a confirmed track that moves.
    assert!(lines.iter().any(|l| l["obstacles"].as_array().is_some_and(|o| !o.is_empty())), "no obstacle in any frame");
    assert!(
        lines.iter().any(|l| l["obstacles"].as_array().unwrap().iter().any(|o| o["moving"] == true && o["track_id"].as_u64() > Some(0))),
        "the pedestrian was never tracked as moving"
    );
    let again = replay(&[], &file);
    assert_eq!(without_times(json_lines(&again)), without_times(lines.clone()), "a replay is not deterministic");

    // MCAP out: every topic; /tf carries odom → base_link and base_link → camera per frame.
    let mcap_dir = dir.path().join("mcap");
    let out = replay(&["--quiet", "--frames", "10", "--record-mcap", mcap_dir.to_str().unwrap()], &file);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.stdout.is_empty(), "--quiet printed lines");
    let mcap_file = std::fs::read_dir(&mcap_dir).unwrap().next().unwrap().unwrap().path();
    let bytes = std::fs::read(&mcap_file).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
    let counts = &summary.stats.as_ref().unwrap().channel_message_counts;
    let mut topics: Vec<(String, u64)> = summary.channels.values().map(|c| (c.topic.clone(), counts.get(&c.id).copied().unwrap_or(0))).collect();
    topics.sort();
    assert_eq!(topics, [("/replay/cloud".into(), 10), ("/replay/depth".into(), 10), ("/replay/scene".into(), 10), ("/tf".into(), 20)]);
}

#[test]
fn damaged_and_foreign_files_are_named_and_good_frames_still_replay() {
    let dir = tempfile::tempdir().unwrap();
    let file = record_pedestrian(dir.path());
    // Cut in the middle of a frame: the frames before it replay, the damage is reported.
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.path().join("cut.rvrcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let out = replay(&[], &cut);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let n = json_lines(&out).len() as u64;
    assert!(n > 0 && n < FRAMES, "{n} frames from a cut file");
    assert!(err.contains("cut.rvrcap") && err.contains(&format!("the {n} frames before it were replayed")), "{err}");
    // Not a recording at all.
    let foreign = dir.path().join("notes.txt");
    std::fs::write(&foreign, "hello, not a capture file\n").unwrap();
    let out = replay(&[], &foreign);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("notes.txt"), "the error does not name the file: {err}");
    // A config with a bad processor value is named too.
    let cfg = dir.path().join("station.toml");
    std::fs::write(&cfg, "[link]\n[link.tls]\nca_cert = 'a'\ncert = 'b'\nkey = 'c'\n[processor.planner]\nmax_linear_mps = -1.0\n").unwrap();
    let out = replay(&["--config", cfg.to_str().unwrap()], &file);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("station.toml") && err.contains("max_linear_mps"), "{err}");
}
