//! Plays a librealsense recording through the realsense source (feature `realsense`).
//!
//! The recording comes from `scripts/make-realsense-recording.py` (pyrealsense2's
//! software_device + recorder); `scripts/setup-librealsense.sh` writes it and
//! exports ROVER_REALSENSE_RECORDING (the .db3) and ROVER_REALSENSE_RECORDING_JSON
//! (what it holds) in target/realsense/env.sh.
#![cfg(feature = "realsense")]

use std::path::PathBuf;
use std::time::Instant;

use rover_agent::source::realsense::{RealsenseParams, RealsenseSource};
use rover_agent::source::{FrameSource, SourceError};

fn recording() -> (PathBuf, serde_json::Value) {
    let path = std::env::var("ROVER_REALSENSE_RECORDING")
        .expect("ROVER_REALSENSE_RECORDING is not set: run scripts/setup-librealsense.sh and source target/realsense/env.sh");
    let json = std::env::var("ROVER_REALSENSE_RECORDING_JSON")
        .expect("ROVER_REALSENSE_RECORDING_JSON is not set");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    (PathBuf::from(path), meta)
}

fn play(real_time: bool) -> (Vec<rover_agent::source::Frame>, f64) {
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

#[test]
fn recording_plays_every_frame_with_its_depth_intrinsics_and_timestamps() {
    let (_, m) = recording();
    let (w, h, n) = (
        m["width"].as_u64().unwrap() as usize,
        m["height"].as_u64().unwrap() as usize,
        m["frames"].as_u64().unwrap(),
    );
    let (frames, _) = play(false);
    assert_eq!(frames.len() as u64, n, "every recorded frame, none dropped");
    let fps = m["fps"].as_f64().unwrap();
    let d0 = m["depth0"].as_u64().unwrap() as u16;
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.sequence, i as u64);
        assert_eq!((f.depth.width as usize, f.depth.height as usize), (w, h));
        let expect_us = (i as f64 * 1e6 / fps).round() as u64;
        assert!(
            f.capture_us.abs_diff(expect_us) <= 2,
            "frame {i}: {} µs, expected {expect_us}",
            f.capture_us
        );
        assert!((f.depth.depth_unit_m - m["depth_unit"].as_f64().unwrap() as f32).abs() < 1e-7);
        assert!((f.intrinsics.fx - m["fx"].as_f64().unwrap() as f32).abs() < 1e-4);
        assert!((f.intrinsics.fy - m["fy"].as_f64().unwrap() as f32).abs() < 1e-4);
        assert!((f.intrinsics.ppx - m["ppx"].as_f64().unwrap() as f32).abs() < 1e-4);
        assert!((f.intrinsics.ppy - m["ppy"].as_f64().unwrap() as f32).abs() < 1e-4);
        for y in 0..h {
            for x in 0..w {
                let expect = if (x, y) == (0, 0) {
                    0
                } else {
                    d0 + 10 * i as u16 + ((x + y) % 7) as u16
                };
                assert_eq!(
                    f.depth.data[y * w + x],
                    expect,
                    "frame {i} pixel ({x}, {y})"
                );
            }
        }
    }
}

#[test]
fn real_time_playback_takes_the_recorded_time() {
    let (_, m) = recording();
    let n = m["frames"].as_f64().unwrap();
    let span = (n - 1.0) / m["fps"].as_f64().unwrap();
    let (frames, secs) = play(true);
    assert!(!frames.is_empty());
    assert!(
        secs >= span * 0.8,
        "real-time playback took {secs:.3} s for a {span:.3} s recording"
    );
}

#[test]
fn a_missing_recording_or_camera_is_a_clear_error() {
    let p = RealsenseParams {
        playback_file: Some("/nonexistent/x.db3".into()),
        ..Default::default()
    };
    match RealsenseSource::open(p) {
        Err(SourceError::Input { path, .. }) => assert!(path.contains("x.db3")),
        other => panic!("expected an input error, got {:?}", other.err()),
    }
    let bad = RealsenseParams {
        width: 123,
        ..Default::default()
    };
    assert!(RealsenseSource::open(bad).is_err());
}
