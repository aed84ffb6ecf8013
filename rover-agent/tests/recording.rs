//! Capture files: round trip, truncation and corruption at many offsets, replay
//! determinism, and a recording process killed with SIGKILL.

use std::path::Path;

use protocol::messages::CodecId;
use rover_agent::recording::{summarize, DamageKind, RecordingReader, RecordingWriter, SyncPolicy};
use rover_agent::source::synthetic::{SyntheticParams, SyntheticSource};
use rover_agent::source::{Frame, FrameSource, Pacing, ReplaySource, SourceError};

fn frames(n: u64) -> (SyntheticSource, Vec<Frame>) {
    let p = SyntheticParams {
        width: 64,
        height: 48,
        fps: 30.0,
        frames: Some(n),
        pacing: Pacing::AsFastAsPossible,
        ..Default::default()
    };
    let mut src = SyntheticSource::new(p).unwrap();
    let mut v = Vec::new();
    while let Some(f) = src.next_frame().unwrap() {
        v.push(f);
    }
    (SyntheticSource::new(p).unwrap(), v)
}

fn write(path: &Path, n: u64, codec: CodecId) -> Vec<Frame> {
    let (src, fs) = frames(n);
    let mut w = RecordingWriter::create(path, &src.info(), codec, SyncPolicy::default()).unwrap();
    for f in &fs {
        w.append(f).unwrap();
    }
    w.finish().unwrap();
    fs
}

/// Reads every complete frame; returns them and the damage report, if any.
fn read_all(path: &Path) -> (Vec<Frame>, Option<rover_agent::recording::Damage>) {
    let mut r = RecordingReader::open(path).unwrap();
    let mut v = Vec::new();
    while let Some(rec) = r.next_record().unwrap() {
        v.push(rec.decode().unwrap());
    }
    (v, r.damage().cloned())
}

/// Byte offset where each frame starts, and the end of the last.
fn frame_offsets(path: &Path) -> Vec<u64> {
    let mut r = RecordingReader::open(path).unwrap();
    let mut v = vec![r.offset()];
    while r.next_record().unwrap().is_some() {
        v.push(r.offset());
    }
    v
}

/// The recording the damage tests cut and corrupt: 6 lossless frames in
/// `dir/full.rvr`; returns the frames, the file's bytes and its frame offsets.
fn damage_fixture(dir: &Path) -> (Vec<Frame>, Vec<u8>, Vec<u64>) {
    let path = dir.join("full.rvr");
    let orig = write(&path, 6, CodecId::DepthLossless);
    let bytes = std::fs::read(&path).unwrap();
    let offsets = frame_offsets(&path);
    (orig, bytes, offsets)
}

#[test]
fn frames_round_trip_with_every_depth_codec() {
    let dir = tempfile::tempdir().unwrap();
    for codec in [
        CodecId::Raw16,
        CodecId::DepthLossless,
        CodecId::DepthSensorPrecision,
    ] {
        let path = dir.path().join(format!("{}.rvr", codec.name()));
        let orig = write(&path, 5, codec);
        let (back, damage) = read_all(&path);
        assert_eq!(damage, None);
        assert_eq!(back.len(), 5);
        for (a, b) in orig.iter().zip(&back) {
            assert_eq!(
                (a.sequence, a.capture_us, a.intrinsics, a.extrinsics),
                (b.sequence, b.capture_us, b.intrinsics, b.extrinsics)
            );
            if codec.is_lossless() {
                assert_eq!(a.depth, b.depth);
            }
        }
        let s = summarize(&path).unwrap();
        assert_eq!(
            (s.frames, s.width, s.height, s.damage.clone()),
            (5, 64, 48, None),
            "{s:?}"
        );
        assert!((s.fps.unwrap() - 30.0).abs() < 0.01, "{s:?}");
    }
}

#[test]
fn existing_files_are_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.rvr");
    write(&path, 2, CodecId::DepthLossless);
    let before = std::fs::read(&path).unwrap();
    let (src, _) = frames(1);
    assert!(RecordingWriter::create(
        &path,
        &src.info(),
        CodecId::DepthLossless,
        SyncPolicy::default()
    )
    .is_err());
    assert_eq!(std::fs::read(&path).unwrap(), before);
}

#[test]
fn truncation_at_any_offset_keeps_the_complete_frames() {
    let dir = tempfile::tempdir().unwrap();
    let (orig, bytes, offsets) = damage_fixture(dir.path());
    let cut_path = dir.path().join("cut.rvr");
    // Every offset inside the frames section, stepping so the test stays quick, plus each boundary ±1.
    let mut cuts: Vec<u64> = (offsets[0]..bytes.len() as u64).step_by(37).collect();
    for &o in &offsets {
        cuts.extend([o.saturating_sub(1), o, o + 1]);
    }
    for cut in cuts
        .into_iter()
        .filter(|&c| c >= offsets[0] && c <= bytes.len() as u64)
    {
        std::fs::write(&cut_path, &bytes[..cut as usize]).unwrap();
        let (back, damage) = read_all(&cut_path);
        let complete = offsets.iter().filter(|&&o| o <= cut).count() as u64 - 1;
        assert_eq!(back.len() as u64, complete, "cut at {cut}");
        assert_eq!(back, orig[..complete as usize], "cut at {cut}");
        if cut == bytes.len() as u64 {
            assert_eq!(damage, None);
            assert!(summarize(&cut_path).unwrap().closed_cleanly, "the whole file is a clean close");
        } else if offsets.contains(&cut) {
            // Every frame is intact, but the missing end record tells a cut from a close.
            assert_eq!(damage, None, "cut at a frame boundary damages no frame");
            let s = summarize(&cut_path).unwrap();
            assert!(!s.closed_cleanly, "cut at {cut} reported as a clean close: {s:?}");
        } else {
            let d = damage.unwrap_or_else(|| panic!("cut at {cut}: no damage reported"));
            assert_eq!(d.frame_index, complete);
            assert_eq!(d.offset, offsets[complete as usize]);
            assert!(matches!(d.kind, DamageKind::Truncated { .. }), "{d}");
            let s = summarize(&cut_path).unwrap();
            assert!(
                s.damage.as_deref().unwrap().contains("file ends inside"),
                "{s:?}"
            );
        }
    }
    // A cut inside the header leaves nothing readable: that is an error, not a panic.
    for cut in [0, 5, 9, offsets[0] as usize - 1] {
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        assert!(
            RecordingReader::open(&cut_path).is_err(),
            "header cut at {cut}"
        );
    }
}

#[test]
fn corrupt_bytes_stop_replay_at_the_damaged_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (orig, bytes, offsets) = damage_fixture(dir.path());
    let bad_path = dir.path().join("bad.rvr");
    for pos in (offsets[0]..bytes.len() as u64).step_by(53) {
        let mut b = bytes.clone();
        b[pos as usize] ^= 0x5a;
        std::fs::write(&bad_path, &b).unwrap();
        let hit = offsets.iter().rposition(|&o| o <= pos).unwrap();
        let (back, damage) = read_all(&bad_path);
        assert_eq!(back, orig[..hit], "flip at {pos}");
        let d = damage.unwrap_or_else(|| panic!("flip at {pos}: no damage reported"));
        assert_eq!(
            (d.frame_index, d.offset),
            (hit as u64, offsets[hit]),
            "flip at {pos}: {d}"
        );
        assert!(
            matches!(
                d.kind,
                DamageKind::Checksum { .. }
                    | DamageKind::BadMarker
                    | DamageKind::BadLength(_)
                    | DamageKind::Truncated { .. }
            ),
            "{d}"
        );
    }
    // Header corruption is reported as a bad header.
    let mut b = bytes.clone();
    b[20] ^= 1;
    std::fs::write(&bad_path, &b).unwrap();
    let err = RecordingReader::open(&bad_path).err().unwrap().to_string();
    assert!(err.contains("not a capture file"), "{err}");
    std::fs::write(&bad_path, b"hello world, not a recording").unwrap();
    assert!(RecordingReader::open(&bad_path).is_err());
}

#[test]
fn replay_is_deterministic_and_reports_damage_once() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.rvr");
    let orig = write(&path, 4, CodecId::DepthLossless);
    for pacing in [Pacing::AsFastAsPossible, Pacing::Stepped] {
        for _ in 0..2 {
            let mut src = ReplaySource::open(&path, pacing).unwrap();
            let mut got = Vec::new();
            while let Some(f) = src.next_frame().unwrap() {
                got.push(f);
            }
            assert_eq!(got, orig);
        }
    }
    // Real-time pacing takes the recorded 3 frame intervals (100 ms at 30 fps).
    let t = std::time::Instant::now();
    let mut src = ReplaySource::open(&path, Pacing::RealTime).unwrap();
    while src.next_frame().unwrap().is_some() {}
    assert!(
        t.elapsed() >= std::time::Duration::from_millis(99),
        "{:?}",
        t.elapsed()
    );

    let bytes = std::fs::read(&path).unwrap();
    let inside_frame_3 = frame_offsets(&path)[4] as usize - 10;
    std::fs::write(&path, &bytes[..inside_frame_3]).unwrap();
    let mut src = ReplaySource::open(&path, Pacing::AsFastAsPossible).unwrap();
    for f in &orig[..3] {
        assert_eq!(&src.next_frame().unwrap().unwrap(), f);
    }
    match src.next_frame() {
        Err(SourceError::Input { detail, .. }) => {
            assert!(detail.contains("frame 3 at byte"), "{detail}")
        }
        other => panic!("expected a damage report, got {other:?}"),
    }
    assert!(src.next_frame().unwrap().is_none());
}

#[cfg(unix)]
#[test]
fn sigkill_mid_recording_loses_at_most_the_frame_being_written() {
    use std::process::{Command, Stdio};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.rvr");
    let mut child = Command::new(env!("CARGO_BIN_EXE_rover-agent"))
        .args([
            "record",
            "--source",
            "synthetic:320x240",
            "--fps",
            "60",
            "--out",
        ])
        .arg(&path)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until a few frames are on disk, then kill -9 (no destructors, no flush).
    let t0 = std::time::Instant::now();
    while std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0) < 200_000 {
        assert!(t0.elapsed().as_secs() < 60, "recorder wrote nothing");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let (back, damage) = read_all(&path);
    assert!(back.len() >= 3, "{} frames", back.len());
    for (i, f) in back.iter().enumerate() {
        assert_eq!(f.sequence, i as u64);
        assert_eq!(
            f.depth,
            protocol::depth_codec::synthetic_frame(320, 240, 1 + i as u64)
        );
    }
    if let Some(d) = damage {
        assert!(
            matches!(d.kind, DamageKind::Truncated { .. }),
            "only a torn last frame is acceptable: {d}"
        );
        assert_eq!(d.frame_index, back.len() as u64);
    }
}

#[test]
fn a_clean_close_is_told_from_a_cut_and_format_1_still_reads() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.rvr");
    let orig = write(&path, 3, CodecId::DepthLossless);
    let s = summarize(&path).unwrap();
    assert!(s.closed_cleanly && s.damage.is_none() && s.unreadable_bytes == 0, "{s:?}");
    // Bytes appended after the end record are damage, not silently ignored.
    let bytes = std::fs::read(&path).unwrap();
    let mut extra = bytes.clone();
    extra.extend_from_slice(b"FRM1garbage");
    std::fs::write(&path, &extra).unwrap();
    let (back, damage) = read_all(&path);
    assert_eq!(back, orig);
    assert_eq!(damage.map(|d| d.kind), Some(DamageKind::AfterEnd));
    // A format-1 file (no end records): every frame reads, no clean close is claimed.
    let offsets = {
        std::fs::write(&path, &bytes).unwrap();
        frame_offsets(&path)
    };
    let mut v1 = bytes[..*offsets.last().unwrap() as usize].to_vec();
    v1[8..10].copy_from_slice(&1u16.to_le_bytes());
    std::fs::write(&path, &v1).unwrap();
    let (back, damage) = read_all(&path);
    assert_eq!((back, damage), (orig, None));
    assert!(!summarize(&path).unwrap().closed_cleanly);
}

#[test]
fn a_frame_whose_depth_unit_contradicts_the_header_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (i, unit) in [f32::NAN, 0.0, -1.0, 0.01].into_iter().enumerate() {
        let path = dir.path().join(format!("u{i}.rvr"));
        let (src, fs) = frames(2);
        let mut w = RecordingWriter::create(&path, &src.info(), CodecId::DepthLossless, SyncPolicy::default()).unwrap();
        w.append(&fs[0]).unwrap();
        let mut rec = rover_agent::recording::FrameRecord::encode(&fs[1], CodecId::DepthLossless).unwrap();
        rec.depth_unit_m = unit;
        w.append_record(&rec).unwrap();
        w.finish().unwrap();
        let (back, damage) = read_all(&path);
        assert_eq!(back.len(), 1, "unit {unit}: the frame before is kept");
        let d = damage.unwrap_or_else(|| panic!("depth unit {unit} accepted"));
        assert!(matches!(d.kind, DamageKind::Inconsistent(_)) && d.to_string().contains("depth unit"), "{d}");
        let mut src = ReplaySource::open(&path, Pacing::AsFastAsPossible).unwrap();
        assert!(src.next_frame().unwrap().is_some());
        assert!(matches!(src.next_frame(), Err(SourceError::Input { .. })), "unit {unit} replayed");
    }
}

#[test]
fn real_time_replay_clamps_a_jump_in_capture_times() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("jump.rvr");
    let (src, fs) = frames(3);
    let mut w = RecordingWriter::create(&path, &src.info(), CodecId::DepthLossless, SyncPolicy::default()).unwrap();
    for (i, f) in fs.iter().enumerate() {
        let mut rec = rover_agent::recording::FrameRecord::encode(f, CodecId::DepthLossless).unwrap();
        // Frame 1 jumps to the end of time, frame 2 back again.
        rec.capture_us = if i == 1 { u64::MAX } else { rec.capture_us };
        w.append_record(&rec).unwrap();
    }
    w.finish().unwrap();
    let t = std::time::Instant::now();
    let mut src = ReplaySource::open(&path, Pacing::RealTime).unwrap();
    let mut n = 0;
    while src.next_frame().unwrap().is_some() {
        n += 1;
    }
    assert_eq!(n, 3);
    let took = t.elapsed();
    // One clamped gap (1 s), then time runs backwards (no wait).
    assert!(took >= rover_agent::recording::MAX_REPLAY_GAP, "{took:?}");
    assert!(took < rover_agent::recording::MAX_REPLAY_GAP * 3, "slept through the jump: {took:?}");
}

/// Error text names the input and the problem once (no path or OS message twice).
#[test]
fn cli_errors_say_what_is_wrong_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.rvr");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rover-agent")).arg("info").arg(&missing).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("missing.rvr").count(), 1, "{err}");
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    // A cut recording: `info` tells a missing end record from a clean close.
    let path = dir.path().join("cut.rvr");
    write(&path, 3, CodecId::DepthLossless);
    let offsets = frame_offsets(&path);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..*offsets.last().unwrap() as usize]).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rover-agent")).arg("info").arg(&path).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("no end record"), "{text}");
}
