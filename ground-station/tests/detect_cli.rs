//! `ground-station detect` end to end: the binary on a real PCL cloud.

use std::path::PathBuf;
use std::process::Command;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/pcl").join(rel)
}

fn detect(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ground-station")).arg("detect").args(args).output().unwrap()
}

const PCL_ARGS: [&str; 14] = [
    "--pass", "z:0:2", "--leaf", "0.01", "--plane-dist", "0.01", "--plane-iters", "1000", "--cluster-tol", "0.02",
    "--cluster-min", "100", "--up", "none",
];

#[test]
fn json_has_the_harness_fields_and_clusters_are_written() {
    let cloud = data("table_scene_mug_stereo_textured.pcd");
    let dir = tempfile::tempdir().unwrap();
    let mut args = vec![cloud.to_str().unwrap()];
    args.extend(PCL_ARGS);
    args.extend(["--json", "--repeat", "3", "--threads", "1", "--write-clusters", dir.path().to_str().unwrap()]);
    let out = detect(&args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("reference/table_scene_mug_stereo_textured.json")).unwrap()).unwrap();
    for k in ["points_in", "after_pass", "after_voxel"] {
        assert_eq!(v[k], reference[k], "{k}");
    }
    for k in ["plane_inliers", "obstacle_points", "clusters", "cluster_sizes", "plane"] {
        assert!(!v[k].is_null(), "{k} missing");
    }
    for k in ["pass", "voxel", "ransac", "cluster", "total"] {
        assert!(v["median_ms"][k].as_f64().unwrap() >= 0.0, "median_ms.{k}");
    }
    let sizes: Vec<u64> = v["cluster_sizes"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()).collect();
    for (i, &size) in sizes.iter().enumerate() {
        let bytes = std::fs::read(dir.path().join(format!("cluster_{i:03}.pcd"))).unwrap();
        assert_eq!(protocol::pcd::parse(&bytes).unwrap().points.len() as u64, size);
    }
}

#[test]
fn bad_inputs_name_the_file_or_parameter() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.pcd");
    let good = std::fs::read(data("sac_plane_test.pcd")).unwrap();
    std::fs::write(&bad, &good[..good.len() / 3 * 2 / 3]).unwrap();
    let out = detect(&[bad.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.pcd"), "{err}");

    let cloud = data("sac_plane_test.pcd");
    for (flag, value, word) in [("--leaf", "0", "leaf"), ("--cluster-tol", "-1", "tolerance"), ("--plane-iters", "0", "max_iterations"), ("--pass", "z:2:1", "greater than max")] {
        let out = detect(&[cloud.to_str().unwrap(), &format!("{flag}={value}")]);
        assert!(!out.status.success(), "{flag} {value}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(word), "{flag} {value}: {err}");
    }
}
