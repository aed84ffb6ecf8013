//! The librealsense recording the realsense tests play, and playing it.

use std::path::PathBuf;
use std::time::Instant;

use rover_agent::source::realsense::{RealsenseParams, RealsenseSource};
use rover_agent::source::FrameSource;

pub fn recording() -> (PathBuf, serde_json::Value) {
    let path = std::env::var("ROVER_REALSENSE_RECORDING")
        .expect("ROVER_REALSENSE_RECORDING is not set: run scripts/setup-librealsense.sh and source target/realsense/env.sh");
    let json = std::env::var("ROVER_REALSENSE_RECORDING_JSON")
        .expect("ROVER_REALSENSE_RECORDING_JSON is not set");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    (PathBuf::from(path), meta)
}

pub fn play(real_time: bool) -> (Vec<rover_agent::source::Frame>, f64) {
    let (path, _) = recording();
    let p = RealsenseParams {
        playback_file: Some(path),
        real_time,
        timeout_ms: 500,
        ..Default::default()
    };
    let mut src = RealsenseSource::open(p).unwrap();
    let t = Instant::now();
    let mut frames = Vec::new();
    while let Some(f) = src.next_frame().unwrap() {
        frames.push(f);
    }
    (frames, t.elapsed().as_secs_f64())
}

