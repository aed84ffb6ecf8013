//! Depth codecs on real frames (PCL's test clouds as 1 mm depth, `tests/data/pcl-depth`)
//! and the `rover-agent codec` / PCD source paths end to end.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

use protocol::camera::{DepthImage, Intrinsics};
use protocol::depth_codec::{decode, encode, sensor_precision_bound_m, synthetic_frame};
use protocol::messages::CodecId;
use rover_agent::source::pcd::PcdSequence;
use rover_agent::source::{FrameSource, Pacing};

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pcl-depth")
}

fn real_frames() -> Vec<(String, DepthImage)> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(data_dir()).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().ends_with(".u16.zst") {
            let img = rover_agent::depth_file::load_depth(&p, None).unwrap();
            v.push((p.file_name().unwrap().to_string_lossy().into_owned(), img));
        }
    }
    v.sort_by(|a, b| a.0.cmp(&b.0));
    assert_eq!(v.len(), 3);
    v
}

/// Runs `rover-agent codec --json ARGS`, checks it succeeded and returns its JSON report.
fn codec_json<S: AsRef<OsStr>>(args: impl IntoIterator<Item = S>) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_rover-agent"))
        .args(["codec", "--json"])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn zstd3_bytes(img: &DepthImage) -> usize {
    let mut raw = Vec::new();
    encode(CodecId::Raw16, img, &mut raw).unwrap();
    zstd::bulk::compress(&raw, 3).unwrap().len()
}

#[test]
fn lossless_is_exact_and_at_most_three_quarters_of_zstd3_on_every_real_frame() {
    for (name, img) in real_frames() {
        let mut out = Vec::new();
        encode(CodecId::DepthLossless, &img, &mut out).unwrap();
        assert_eq!(
            decode(CodecId::DepthLossless, &out, img.width, img.height).unwrap(),
            img.data,
            "{name}"
        );
        let z = zstd3_bytes(&img);
        assert!(
            out.len() * 4 <= z * 3,
            "{name}: lossless {} B vs zstd-3 {z} B",
            out.len()
        );
    }
}

#[test]
fn sensor_precision_meets_its_bound_and_halves_zstd3_on_every_real_frame() {
    for (name, img) in real_frames() {
        let mut out = Vec::new();
        encode(CodecId::DepthSensorPrecision, &img, &mut out).unwrap();
        let back = decode(CodecId::DepthSensorPrecision, &out, img.width, img.height).unwrap();
        for (&o, &d) in img.data.iter().zip(&back) {
            assert_eq!(o == 0, d == 0, "{name}");
            let err = (o as f64 - d as f64).abs() * 0.001;
            assert!(
                err <= sensor_precision_bound_m(o as f64 * 0.001) + 1e-9,
                "{name}: {o} -> {d}"
            );
        }
        let z = zstd3_bytes(&img);
        assert!(
            out.len() * 2 <= z,
            "{name}: sensor-precision {} B vs zstd-3 {z} B",
            out.len()
        );
    }
}

#[test]
fn codec_command_prints_json_measurements() {
    let file = data_dir().join("table_scene_mug_stereo_textured.640x480.u16.zst");
    for codec in ["lossless", "sensor-precision", "zstd-3", "raw16"] {
        let v = codec_json([
            OsStr::new("--runs"),
            OsStr::new("20"),
            OsStr::new("--codec"),
            OsStr::new(codec),
            file.as_os_str(),
        ]);
        assert_eq!(v["codec"], codec);
        assert_eq!(v["pixels"], 640 * 480);
        assert_eq!(v["valid"], 209_280);
        assert!(v["bytes"].as_u64().unwrap() > 1000);
        assert_eq!(v["lossless"], codec != "sensor-precision");
        assert_eq!(v["within_bound"], true);
        if codec != "sensor-precision" {
            assert_eq!(v["max_abs_error_mm"], 0.0);
        }
        for k in ["bits_per_valid_px", "encode_ms", "decode_ms"] {
            assert!(v[k].as_f64().unwrap() > 0.0, "{k}");
        }
    }
    let v = codec_json(["--synthetic", "96x64", "--codec", "lossless"]);
    assert_eq!(v["pixels"], 96 * 64);
    assert_eq!((v["width"].as_u64(), v["height"].as_u64(), v["cpu_level"].as_str()), (Some(96), Some(64), Some(protocol::depth_codec::cpu_level().name())));
    // The lower levels' code (what a CPU without AVX2 runs) codes the same bytes;
    // `--write-u16` writes the very pixels measured.
    let dir = tempfile::tempdir().unwrap();
    let u16_path = dir.path().join("frame.u16");
    for codec in ["lossless", "sensor-precision"] {
        let fast = codec_json([OsStr::new("--runs"), OsStr::new("20"), OsStr::new("--codec"), OsStr::new(codec), file.as_os_str()]);
        for level in ["v2", "baseline"] {
            let lower = codec_json([
                OsStr::new("--runs"),
                OsStr::new("20"),
                OsStr::new("--codec"),
                OsStr::new(codec),
                OsStr::new("--cpu-level"),
                OsStr::new(level),
                OsStr::new("--write-u16"),
                u16_path.as_os_str(),
                file.as_os_str(),
            ]);
            // The CPU's own level where that is lower (a CPU without SSE4.2 runs the baseline).
            let ran = lower["cpu_level"].as_str().unwrap().to_string();
            assert!(ran == level || ran == "baseline", "{level}: ran {ran}");
            assert_eq!(lower["bytes"], fast["bytes"], "{codec} {level}");
        }
    }
    let written = std::fs::read(&u16_path).unwrap();
    assert_eq!(written.len(), 640 * 480 * 2);
    let valid = written.chunks_exact(2).filter(|c| u16::from_le_bytes([c[0], c[1]]) != 0).count();
    assert_eq!(valid, 209_280);
    // Bad input: a clear error, not a panic.
    let out = Command::new(env!("CARGO_BIN_EXE_rover-agent"))
        .args(["codec", "--codec", "nope"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown codec"));
    let out = Command::new(env!("CARGO_BIN_EXE_rover-agent"))
        .args(["codec", "--cpu-level", "v4"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--cpu-level") && err.contains("unknown x86-64 level \"v4\""), "{err}");
}

/// Writes an organized PCD of the synthetic frame seen through `intr` (NaN where no depth).
fn write_pcd(path: &Path, intr: &Intrinsics, seed: u64) -> DepthImage {
    let img = synthetic_frame(intr.width, intr.height, seed);
    let mut pts = Vec::new();
    for (i, &d) in img.data.iter().enumerate() {
        let (u, v) = (
            (i % intr.width as usize) as f32,
            (i / intr.width as usize) as f32,
        );
        if d == 0 {
            pts.push([f32::NAN; 3]);
        } else {
            let z = d as f32 * 0.001;
            pts.push([
                (u - intr.ppx) / intr.fx * z,
                (v - intr.ppy) / intr.fy * z,
                z,
            ]);
        }
    }
    let cloud = protocol::pcd::PointCloud {
        width: intr.width,
        height: intr.height,
        viewpoint: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        points: pts,
    };
    let mut bytes = Vec::new();
    protocol::pcd::write_pcd_binary(&cloud, &mut bytes);
    std::fs::write(path, bytes).unwrap();
    img
}

#[test]
fn pcd_folder_plays_as_depth_frames_with_estimated_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let intr = Intrinsics {
        ppx: 81.0,
        ppy: 58.5,
        ..Intrinsics::from_fov(160, 120, 1.2, 0.9)
    };
    let imgs: Vec<DepthImage> = (0..3)
        .map(|i| write_pcd(&dir.path().join(format!("f{i}.pcd")), &intr, 10 + i))
        .collect();
    std::fs::write(dir.path().join("notes.txt"), "ignored").unwrap();
    let mut src = PcdSequence::open(
        dir.path(),
        Default::default(),
        10.0,
        Pacing::AsFastAsPossible,
    )
    .unwrap();
    let info = src.info();
    assert!(
        (info.intrinsics.fx - intr.fx).abs() < 0.05
            && (info.intrinsics.ppy - intr.ppy).abs() < 0.05,
        "{:?}",
        info.intrinsics
    );
    for (i, img) in imgs.iter().enumerate() {
        let f = src.next_frame().unwrap().unwrap();
        assert_eq!((f.sequence, f.capture_us), (i as u64, i as u64 * 100_000));
        assert_eq!(&f.depth.data, &img.data);
    }
    assert!(src.next_frame().unwrap().is_none());
    // The codec command reads PCD too.
    let f0 = dir.path().join("f0.pcd");
    let v = codec_json([
        OsStr::new("--codec"),
        OsStr::new("lossless"),
        f0.as_os_str(),
    ]);
    assert_eq!(v["valid"], imgs[0].data.iter().filter(|&&d| d != 0).count());
    // An unorganized or broken PCD is a clear error.
    std::fs::write(dir.path().join("bad.pcd"), b"VERSION 0.7\nFIELDS x\n").unwrap();
    let err = PcdSequence::open(
        &dir.path().join("bad.pcd"),
        Default::default(),
        10.0,
        Pacing::AsFastAsPossible,
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("bad.pcd"), "{err}");
}
