//! The realsense source's pacing and errors on a librealsense recording
//! (see `realsense_playback.rs` for why these run in a process of their own).
#![cfg(feature = "realsense")]

mod realsense_common;


use realsense_common::{play, recording};
use rover_agent::source::realsense::{RealsenseParams, RealsenseSource};
use rover_agent::source::SourceError;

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
