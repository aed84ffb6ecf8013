//! `rover-agent export`, the real binary: a capture file's frames as 16-bit
//! depth PNGs equal to the recorded depth, and as PCD / PLY clouds with the
//! deprojected points, in the camera or the rover frame; existing files are
//! never overwritten, and a cut capture exports what came before the cut.

use std::path::Path;
use std::process::Command;

use protocol::camera::{deproject, RangeLimits};
use protocol::messages::CodecId;
use rover_agent::recording::{RecordingWriter, SyncPolicy};
use rover_agent::source::synthetic::{SyntheticParams, SyntheticSource};
use rover_agent::source::{Frame, FrameSource, Pacing};

fn record(path: &Path, n: u64) -> Vec<Frame> {
    let p = SyntheticParams { width: 64, height: 48, fps: 30.0, frames: Some(n), pacing: Pacing::AsFastAsPossible, ..Default::default() };
    let mut src = SyntheticSource::new(p).unwrap();
    let mut w = RecordingWriter::create(path, &src.info(), CodecId::DepthLossless, SyncPolicy::default()).unwrap();
    let mut v = Vec::new();
    while let Some(f) = src.next_frame().unwrap() {
        w.append(&f).unwrap();
        v.push(f);
    }
    w.finish().unwrap();
    v
}

fn export(file: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_rover-agent")).arg("export").arg(file).args(args).output().unwrap()
}

#[test]
fn pngs_hold_the_recorded_depth_and_clouds_the_deprojected_points() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cap.rvrcap");
    let frames = record(&file, 3);
    let png_dir = dir.path().join("png");
    let out = export(&file, &["--to", "png", "--out", png_dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in &frames {
        let bytes = std::fs::read(png_dir.join(format!("frame-{:06}.png", f.sequence))).unwrap();
        let mut r = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
        let unit = r.info().uncompressed_latin1_text.iter().find(|t| t.keyword == "depth_unit_m").map(|t| t.text.clone());
        assert_eq!(unit.as_deref(), Some("0.001"));
        let mut buf = vec![0; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height, info.bit_depth, info.color_type), (64, 48, png::BitDepth::Sixteen, png::ColorType::Grayscale));
        let depth: Vec<u16> = buf[..info.buffer_size()].chunks(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
        assert_eq!(depth, f.depth.data, "frame {}: the PNG is not the recorded depth", f.sequence);
    }
    // Again into the same folder: refused, naming the file, nothing overwritten.
    let out = export(&file, &["--to", "png", "--out", png_dir.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("frame-000000.png"), "{}", String::from_utf8_lossy(&out.stderr));

    for (to, frame) in [("pcd", "camera"), ("ply", "rover")] {
        let cloud_dir = dir.path().join(format!("{to}-{frame}"));
        let out = export(&file, &["--to", to, "--frame", frame, "--frames", "1", "--out", cloud_dir.to_str().unwrap()]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert_eq!(std::fs::read_dir(&cloud_dir).unwrap().count(), 1, "--frames 1");
        let mut want = Vec::new();
        deproject(&frames[0].depth, &frames[0].intrinsics, RangeLimits::default(), 1, &mut want).unwrap();
        if frame == "rover" {
            frames[0].extrinsics.to_rover_frame(&mut want);
        }
        let bytes = std::fs::read(cloud_dir.join(format!("frame-000000.{to}"))).unwrap();
        let got = if to == "pcd" {
            protocol::pcd::parse(&bytes).unwrap().points
        } else {
            let head = b"end_header\n";
            let at = bytes.windows(head.len()).position(|w| w == head).unwrap() + head.len();
            assert!(String::from_utf8_lossy(&bytes[..at]).contains(&format!("element vertex {}", want.len())));
            bytes[at..].chunks(12).map(|c| [0, 4, 8].map(|o| f32::from_le_bytes(c[o..o + 4].try_into().unwrap()))).collect()
        };
        assert!(!want.is_empty());
        assert_eq!(got, want, "{to} in the {frame} frame");
    }
}

#[test]
fn a_cut_capture_exports_the_frames_before_the_cut_and_bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cap.rvrcap");
    record(&file, 4);
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.path().join("cut.rvrcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 40]).unwrap();
    let out_dir = dir.path().join("out");
    let out = export(&cut, &["--to", "png", "--out", out_dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let n = std::fs::read_dir(&out_dir).unwrap().count();
    assert!((1..4).contains(&n), "{n} frames from a cut file");
    assert!(err.contains("cut.rvrcap") && err.contains(&format!("the {n} frames before it were exported")), "{err}");
    let out = export(&dir.path().join("missing.rvrcap"), &["--to", "ply", "--out", out_dir.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("missing.rvrcap"));
    let out = export(&file, &["--to", "ply", "--max-range=-3", "--out", out_dir.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--max-range"));
}
