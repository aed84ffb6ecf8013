//! The workspace's shape, checked: two programs that meet only through the
//! protocol. (README "Architecture".)
//!
//! - `protocol` depends on no crate of ours and on no async runtime or socket
//!   crate, even with every feature on (its feature `quic` brings quinn-proto,
//!   the sans-IO half of quinn);
//! - `ground-station` and `rover-agent` never depend on each other, in any
//!   kind of dependency (normal, dev or build);
//! - `link-io` (the tokio + quinn edge both ends share), `rover-sim` (the
//!   simulator) and `rover-recording` (capture files, replayed by both ends)
//!   depend on `protocol` and nothing else of ours;
//! - only the demo (`rover-demo`) and this crate depend on both ends.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

fn cargo() -> Command {
    let mut c = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    c
}

/// Each workspace package and the workspace packages it names as a dependency (any kind).
fn workspace_edges() -> BTreeMap<String, BTreeSet<String>> {
    let out = cargo().args(["metadata", "--format-version", "1", "--no-deps", "--offline"]).output().expect("cargo metadata runs");
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON");
    let packages = meta["packages"].as_array().expect("packages");
    let ours: BTreeSet<String> = packages.iter().map(|p| p["name"].as_str().unwrap().to_string()).collect();
    packages
        .iter()
        .map(|p| {
            let deps = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|n| ours.contains(n))
                .collect();
            (p["name"].as_str().unwrap().to_string(), deps)
        })
        .collect()
}

#[test]
fn the_two_ends_meet_only_through_the_protocol() {
    let edges = workspace_edges();
    for name in ["protocol", "link-io", "rover-sim", "rover-recording", "rover-agent", "ground-station", "rover-demo", "integration-tests"] {
        assert!(edges.contains_key(name), "workspace has no package {name}: {:?}", edges.keys());
    }
    let deps = |n: &str| edges[n].iter().map(String::as_str).collect::<Vec<_>>();
    assert!(deps("protocol").is_empty(), "protocol depends on {:?}", deps("protocol"));
    assert_eq!(deps("link-io"), ["protocol"], "link-io");
    assert_eq!(deps("rover-sim"), ["protocol"], "rover-sim");
    assert_eq!(deps("rover-recording"), ["protocol"], "rover-recording");
    assert!(!edges["ground-station"].contains("rover-agent"), "ground-station depends on rover-agent");
    assert!(!edges["rover-agent"].contains("ground-station"), "rover-agent depends on ground-station");
    let both: Vec<&str> = edges
        .iter()
        .filter(|(_, d)| d.contains("rover-agent") && d.contains("ground-station"))
        .map(|(n, _)| n.as_str())
        .collect();
    assert_eq!(both, ["integration-tests", "rover-demo"], "only the demo and the tests may depend on both ends");
}

#[test]
fn protocol_pulls_in_no_async_runtime_or_sockets() {
    let out = cargo()
        .args(["tree", "-p", "protocol", "--all-features", "-e", "normal", "--prefix", "none", "--offline"])
        .output()
        .expect("cargo tree runs");
    assert!(out.status.success(), "cargo tree: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let crates: BTreeSet<&str> = text.lines().filter_map(|l| l.split_whitespace().next()).collect();
    assert!(crates.contains("quinn-proto"), "the quic feature's sans-IO core is there: {crates:?}");
    for banned in ["tokio", "quinn", "quinn-udp", "mio", "socket2", "async-std", "smol", "futures-io", "link-io", "rover-agent", "ground-station"] {
        assert!(!crates.contains(banned), "protocol pulls in {banned}");
    }
}

/// `rust-version` is true: every workspace package declares it, and no
/// dependency the lock file resolves for Linux needs a newer Rust.
#[test]
fn rust_version_covers_every_locked_dependency() {
    let out = cargo()
        .args(["metadata", "--format-version", "1", "--filter-platform", "x86_64-unknown-linux-gnu", "--offline"])
        .output()
        .expect("cargo metadata runs");
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let version = |v: &str| -> (u32, u32) {
        let mut it = v.split('.').map(|p| p.parse::<u32>().unwrap_or(0));
        (it.next().unwrap_or(0), it.next().unwrap_or(0))
    };
    let members: BTreeSet<&str> = meta["workspace_members"].as_array().unwrap().iter().filter_map(|m| m.as_str()).collect();
    let resolved: BTreeSet<&str> = meta["resolve"]["nodes"].as_array().unwrap().iter().filter_map(|n| n["id"].as_str()).collect();
    let mut ours = None;
    let mut needed = ((0, 0), String::new());
    for p in meta["packages"].as_array().unwrap() {
        let id = p["id"].as_str().unwrap();
        let rv = p["rust_version"].as_str();
        if members.contains(id) {
            let rv = rv.unwrap_or_else(|| panic!("{} has no rust-version (rust-version.workspace = true)", p["name"]));
            assert!(ours.is_none_or(|o| o == rv), "{} says rust-version {rv}, others {ours:?}", p["name"]);
            ours = Some(rv);
        } else if let (Some(rv), true) = (rv, resolved.contains(id)) {
            if version(rv) > needed.0 {
                needed = (version(rv), format!("{} {}", p["name"], p["version"]));
            }
        }
    }
    let ours = version(ours.expect("workspace packages"));
    assert!(ours >= needed.0, "rust-version {ours:?} is older than {:?}, which {} needs", needed.0, needed.1);
}
