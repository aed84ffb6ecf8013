//! What packagers and users get from the binaries besides their work:
//! `--version` with the git revision, shell completions and man pages for
//! both programs, and `link-bench --help`.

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
