//! `ground-station eval` end to end: the binary's JSON and its labelled export.

use std::process::Command;

fn eval(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ground-station")).arg("eval").args(args).output().unwrap()
}

#[test]
fn json_per_world_and_method_and_a_labelled_export() {
    let dir = tempfile::tempdir().unwrap();
    let out = eval(&["low_box", "--resolution", "424x240", "--frames", "4", "--json", "--export", dir.path().to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let methods = v["worlds"]["low_box"].as_array().unwrap();
    assert_eq!(methods.iter().map(|m| m["method"].as_str().unwrap()).collect::<Vec<_>>(), ["zones", "plane"]);
    for m in methods {
        assert_eq!(m["frames"], 4);
        assert!(m["ground"]["f1"].as_f64().unwrap() > 0.5, "{m}");
        assert!(m["points"].as_u64().unwrap() > 10_000, "{m}");
    }
    // The export: an index and one binary PCD per frame, x y z and a truth label in 1..=3.
    let index: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("index.json")).unwrap()).unwrap();
    assert!((index["sensor_height_m"].as_f64().unwrap() - 0.25).abs() < 1e-6);
    let files = index["worlds"]["low_box"].as_array().unwrap();
    assert_eq!(files.len(), 4);
    let bytes = std::fs::read(dir.path().join("low_box").join(files[0].as_str().unwrap())).unwrap();
    let header_end = bytes.windows(12).position(|w| w == b"DATA binary\n").unwrap() + 12;
    let header = String::from_utf8_lossy(&bytes[..header_end]);
    assert!(header.contains("FIELDS x y z label\n") && header.contains("TYPE F F F U\n"), "{header}");
    let n: usize = header.lines().find_map(|l| l.strip_prefix("POINTS ")).unwrap().parse().unwrap();
    assert_eq!(bytes.len() - header_end, n * 16);
    let labels: Vec<u32> = bytes[header_end..].chunks(16).map(|r| u32::from_le_bytes(r[12..16].try_into().unwrap())).collect();
    assert!(labels.iter().all(|l| (1..=3).contains(l)) && labels.contains(&1) && labels.contains(&3));
}

#[test]
fn unknown_world_is_a_clear_error() {
    let out = eval(&["no_such_world", "--frames", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no_such_world") && err.contains("indoor_three"), "{err}");
}
