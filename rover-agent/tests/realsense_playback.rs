//! Plays a librealsense recording through the realsense source (feature `realsense`).
//!
//! The recording comes from `scripts/make-realsense-recording.py` (pyrealsense2's
//! software_device + recorder); `scripts/setup-librealsense.sh` writes it and
//! exports ROVER_REALSENSE_RECORDING (the .db3) and ROVER_REALSENSE_RECORDING_JSON
//! (what it holds) in target/realsense/env.sh.
//!
//! This test has its process to itself: after another playback in the same
//! process, librealsense (2.59) now and then loses a recording's last frame
//! (seen 3 times in 14 runs of three tests in one process, never in 20 alone).
//! The other playback tests are in `realsense_playback_pacing.rs`.
#![cfg(feature = "realsense")]

mod realsense_common;

use realsense_common::{play, recording};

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

