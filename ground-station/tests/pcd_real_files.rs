//! The PCD reader on PCL's real files, and on every way of damaging them.

use std::path::PathBuf;

use protocol::pcd::{self, PointCloud};

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/pcl").join(rel)).unwrap()
}

#[test]
fn reads_organized_compressed_and_ascii_files() {
    let c = pcd::parse(&read("table_scene_mug_stereo_textured.pcd")).unwrap();
    assert_eq!((c.width, c.height, c.points.len()), (640, 480, 307200));
    let nan = c.points.iter().filter(|p| p[0].is_nan()).count();
    assert!(nan > 0 && nan < 307200, "{nan} NaN points");
    // The z of every finite point is a plausible depth (misaligned fields would give garbage).
    assert!(c.points.iter().filter(|p| p[2].is_finite()).all(|p| p[2] > 0.0 && p[2] < 10.0));

    let s = pcd::parse(&read("sac_plane_test.pcd")).unwrap();
    assert_eq!((s.width, s.height, s.points.len()), (3283, 1, 3283));
    // First line of the file: "1.068 0.094720997 -0.016231 …" (then 4 normal/curvature fields).
    let want: Vec<f32> = ["1.068", "0.094720997", "-0.016231"].iter().map(|v| v.parse().unwrap()).collect();
    assert_eq!(s.points[0].to_vec(), want);
}

#[test]
fn binary_writer_round_trips_real_clouds() {
    let c = pcd::parse(&read("milk_cartoon_all_small_clorox.pcd")).unwrap();
    let mut buf = Vec::new();
    pcd::write_pcd_binary(&c, &mut buf);
    let back = pcd::parse(&buf).unwrap();
    assert_eq!((back.width, back.height), (c.width, c.height));
    assert!(back.points.iter().zip(&c.points).all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())));
    // PCL's own binary output reads the same after our rewrite.
    let v = pcd::parse(&read("reference/milk_cartoon_all_small_clorox_voxel.pcd")).unwrap();
    let mut buf = Vec::new();
    pcd::write_pcd_binary(&PointCloud::unorganized(v.points.clone()), &mut buf);
    assert_eq!(pcd::parse(&buf).unwrap().points, v.points);
}

/// Truncations at many offsets, flipped bytes and header edits: always Ok or Err, never a panic.
#[test]
fn damaged_files_never_panic() {
    for name in ["table_scene_mug_stereo_textured.pcd", "sac_plane_test.pcd", "reference/table_scene_mug_stereo_textured_voxel.pcd"] {
        let good = read(name);
        let header_end = good.windows(5).position(|w| w == b"DATA ").unwrap() + 30;
        let mut cuts: Vec<usize> = (0..header_end.min(good.len())).collect();
        cuts.extend((0..200).map(|i| i * good.len() / 200));
        for cut in cuts {
            let r = pcd::parse(&good[..cut]);
            if cut < good.len() && cut > header_end + 8 {
                assert!(r.is_err() || name.ends_with("sac_plane_test.pcd"), "{name} cut at {cut} parsed");
            }
        }
        let mut x: u64 = 0x243f6a8885a308d3;
        for _ in 0..300 {
            let mut bad = good.clone();
            for _ in 0..4 {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                let at = (x as usize) % bad.len().min(header_end + 4096);
                bad[at] = (x >> 32) as u8;
            }
            let _ = pcd::parse(&bad);
        }
    }
    for edit in [("POINTS 307200", "POINTS 999999999"), ("WIDTH 640", "WIDTH 4000000000"), ("SIZE 4 4 4 4", "SIZE 4 4 4 9"), ("COUNT 1 1 1 1", "COUNT 1 1 1 0")] {
        let text = read("table_scene_mug_stereo_textured.pcd");
        let head_len = text.windows(23).position(|w| w == b"DATA binary_compressed\n").unwrap() + 23;
        let head = std::str::from_utf8(&text[..head_len]).unwrap().replace(edit.0, edit.1);
        let mut bad = head.into_bytes();
        bad.extend_from_slice(&text[head_len..]);
        let e = pcd::parse(&bad).unwrap_err();
        assert!(!e.to_string().is_empty(), "{edit:?}");
    }
}
