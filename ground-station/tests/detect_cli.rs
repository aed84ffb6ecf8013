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

fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// A camera PCD is read in the camera frame by default: pass-through on
/// depth, no ground prior, so the table is the plane (rover-frame defaults
/// dropped half the image and took a small plane for the ground).
#[test]
fn camera_frame_is_the_default_and_says_so() {
    let cloud = data("table_scene_mug_stereo_textured.pcd");
    let out = detect(&[cloud.to_str().unwrap(), "--json"]);
    let v = json_of(&out);
    assert_eq!(v["frame"], "camera");
    let (n, pass, voxels, inliers) =
        (v["points_in"].as_u64().unwrap(), v["after_pass"].as_u64().unwrap(), v["after_voxel"].as_u64().unwrap(), v["plane_inliers"].as_u64().unwrap());
    assert!(pass * 3 > n * 2, "the pass-through kept {pass} of {n}");
    assert!(inliers * 3 > voxels, "plane of {inliers} of {voxels} voxels is not the table");
    assert!(String::from_utf8_lossy(&out.stderr).is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
    let obstacles = v["obstacles"].as_array().unwrap();
    assert!(!obstacles.is_empty());
    for o in obstacles {
        let (lo, hi, c) = (&o["min"], &o["max"], &o["centroid"]);
        for k in 0..3 {
            let (lo, hi, c) = (lo[k].as_f64().unwrap(), hi[k].as_f64().unwrap(), c[k].as_f64().unwrap());
            assert!(lo <= c && c <= hi, "{o}");
        }
        assert!(o["nearest_m"].as_f64().unwrap() > 0.0 && o["points"].as_u64().unwrap() > 0, "{o}");
    }
    let table = detect(&[cloud.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(text.contains("frame            camera (pass-through Z 0.1..4 m, ground plane, no prior)"), "{text}");
}

/// Rover-frame settings on a camera-frame cloud are what a user gets wrong:
/// the result says so on stderr.
#[test]
fn a_frame_that_does_not_fit_is_warned_about() {
    let cloud = data("table_scene_mug_stereo_textured.pcd");
    let out = detect(&[cloud.to_str().unwrap(), "--pass", "x:0.1:4", "--up", "0,0,1", "--json"]);
    json_of(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("warning") && err.contains("pass-through kept") && err.contains("--frame"), "{err}");
    assert!(err.contains("table_scene_mug_stereo_textured.pcd"), "{err}");
}

/// `--frame rover` moves the camera's points by its mount: a floor seen by a
/// camera 0.4 m up, tilted 20° down, becomes z = 0, and a box on it stands where it is.
#[test]
fn rover_frame_uses_the_camera_mount() {
    let mount = protocol::camera::Extrinsics { height_m: 0.4, pitch_rad: 20f32.to_radians(), ..Default::default() };
    let (r, t) = mount.camera_to_rover();
    let to_camera = |p: [f32; 3]| {
        let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
        // The inverse of a rotation is its transpose.
        [0, 1, 2].map(|i| r[0][i] * d[0] + r[1][i] * d[1] + r[2][i] * d[2])
    };
    let mut points = Vec::new();
    for i in 0..150 {
        for j in 0..100 {
            points.push(to_camera([0.5 + i as f32 * 0.02, -1.0 + j as f32 * 0.02, 0.0]));
        }
    }
    // A 0.3 m box, 2 m ahead.
    for i in 0..15 {
        for j in 0..15 {
            for (x, y, z) in [(1.85, -0.15 + i as f32 * 0.02, j as f32 * 0.02), (1.85 + i as f32 * 0.02, -0.15 + j as f32 * 0.02, 0.3)] {
                points.push(to_camera([x, y, z]));
            }
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("floor_and_box.pcd");
    let mut buf = Vec::new();
    protocol::pcd::write_pcd_binary(&protocol::pcd::PointCloud::unorganized(points), &mut buf);
    std::fs::write(&file, buf).unwrap();
    let out = detect(&[file.to_str().unwrap(), "--frame", "rover", "--camera-height", "0.4", "--camera-pitch", "20", "--json"]);
    let v = json_of(&out);
    assert_eq!((&v["frame"], &v["ground"]), (&serde_json::json!("rover"), &serde_json::json!("zones")));
    assert!(v["ground_zones"].as_u64().unwrap() >= 10, "{v}");
    let obstacles = v["obstacles"].as_array().unwrap();
    assert_eq!(obstacles.len(), 1, "{obstacles:?}");
    let c = &obstacles[0]["centroid"];
    assert!((c[0].as_f64().unwrap() - 2.0).abs() < 0.1 && c[1].as_f64().unwrap().abs() < 0.1, "box at {c}");
    assert!(String::from_utf8_lossy(&out.stderr).is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
    // The paper's single plane, in the same frame, is the floor at z = 0.
    let out = detect(&[file.to_str().unwrap(), "--frame", "rover", "--camera-height", "0.4", "--camera-pitch", "20", "--ground", "plane", "--json"]);
    let v = json_of(&out);
    let plane: Vec<f64> = v["plane"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert!(plane[2].abs() > 0.999 && plane[3].abs() < 0.01, "the floor is not z = 0: {plane:?}");
    assert_eq!(v["obstacles"].as_array().unwrap().len(), 1);
}

/// A params file overrides the frame's defaults key by key, and can say "no ground prior".
#[test]
fn a_params_file_overrides_the_frame_defaults_key_by_key() {
    let dir = tempfile::tempdir().unwrap();
    let params = dir.path().join("p.toml");
    std::fs::write(&params, "ground = \"plane\"\n[pass]\nmin = 0.2\n[ransac]\nup_axis = \"none\"\n").unwrap();
    let cloud = data("table_scene_mug_stereo_textured.pcd");
    let out = detect(&[cloud.to_str().unwrap(), "--frame", "rover", "--params", params.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("rover (pass-through X 0.2..4 m, ground plane, no prior)"), "{text}");
    // Zones need the rover frame's up axis: saying "none" with them is an error that names the key.
    std::fs::write(&params, "[ransac]\nup_axis = \"none\"\n").unwrap();
    let out = detect(&[cloud.to_str().unwrap(), "--frame", "rover", "--params", params.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("ground") && err.contains("zones"), "{err}");
    std::fs::write(&params, "[ransac]\nup_axis = \"sideways\"\n").unwrap();
    let out = detect(&[cloud.to_str().unwrap(), "--params", params.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("p.toml") && err.contains("sideways"), "{err}");
}
