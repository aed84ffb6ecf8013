//! What packagers and users get from the binaries besides their work:
//! `--version` with the git revision, shell completions and man pages for
//! both programs, `link-bench --help`, and printing subcommands that end
//! quietly under `| head`.

use std::process::Command;

use integration_tests::workspace_bin;

fn stdout(bin: &str, args: &[&str]) -> String {
    let out = Command::new(workspace_bin(bin)).args(args).output().unwrap();
    assert!(out.status.success(), "{bin} {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn both_programs_name_their_revision_and_ship_completions_and_man_pages() {
    for (bin, subcommands) in [("ground-station", ["serve", "pair", "replay"]), ("rover-agent", ["run", "record", "export"])] {
        let v = stdout(bin, &["--version"]);
        // "NAME 0.1.0 (REV)": REV is 12 hex digits (+ "-dirty"), or "unknown" outside git.
        let rev = v.trim().strip_prefix(&format!("{bin} {} (", env!("CARGO_PKG_VERSION"))).and_then(|r| r.strip_suffix(')')).unwrap_or_else(|| panic!("{v}"));
        let hex = rev.trim_end_matches("-dirty");
        assert!(rev == "unknown" || (hex.len() == 12 && hex.chars().all(|c| c.is_ascii_hexdigit())), "{bin} --version: {v}");
        for shell in ["bash", "zsh", "fish"] {
            let script = stdout(bin, &["completions", shell]);
            for s in subcommands {
                assert!(script.contains(s), "{bin} completions {shell} lacks {s}");
            }
        }
        let man = stdout(bin, &["man"]);
        assert!(man.starts_with(".ie") || man.contains(".TH"), "{bin} man is not roff");
        for s in subcommands {
            assert!(man.contains(&format!(".TH {bin}-{s} 1")), "{bin} man has no page for {s}");
        }
    }
    let out = Command::new(workspace_bin("ground-station")).args(["completions", "tcsh"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("tcsh"));
}

#[test]
fn link_bench_has_help_and_refuses_bad_values_by_name() {
    let help = stdout("link-bench", &["--help"]);
    for opt in ["--seconds", "--congestion", "--transport", "--processor", "--dump"] {
        assert!(help.contains(opt), "link-bench --help lacks {opt}");
    }
    for (args, named) in [(&["--congestion", "vegas"][..], "vegas"), (&["--seconds", "0"][..], "--seconds")] {
        let out = Command::new(workspace_bin("link-bench")).args(args).output().unwrap();
        assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains(named), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
}

/// `… | head`: a printing subcommand whose stdout closes ends quietly (by
/// SIGPIPE, as Unix tools end), not with a panic in `println!`.
#[cfg(unix)]
#[test]
fn printing_subcommands_end_quietly_when_stdout_closes() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::Stdio;
    let cloud = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../ground-station/tests/data/pcl/table_scene_mug_stereo_textured.pcd");
    let cloud = cloud.to_str().unwrap();
    for (bin, args) in [
        ("rover-agent", vec!["codec", "--synthetic", "96x64", "--codec", "all", "--runs", "40"]),
        ("rover-agent", vec!["man"]),
        ("ground-station", vec!["detect", cloud, "--leaf", "0.01", "--up", "none"]),
        ("ground-station", vec!["man"]),
    ] {
        let mut child = Command::new(workspace_bin(bin)).args(&args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        // Nobody reads: what the program prints goes to a pipe without a reader.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{bin} {args:?}: {err}");
        // 13: SIGPIPE on Linux and the BSDs.
        assert!(out.status.signal() == Some(13) || out.status.success(), "{bin} {args:?}: {:?}: {err}", out.status);
    }
}
