//! Build script of `ground-station` and `rover-agent`: puts the git revision
//! into `--version` (`GIT_REV`; "unknown" outside a git checkout, as when
//! built from a source tarball).

fn main() {
    let git = |args: &[&str]| {
        std::process::Command::new("git").args(args).output().ok().filter(|o| o.status.success()).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let rev = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    // Uncommitted changes to tracked files: the binary is not that revision.
    let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    println!("cargo:rustc-env=GIT_REV={rev}{}", if dirty { "-dirty" } else { "" });
    // Both packages sit one folder below the workspace root.
    for p in ["../.git/HEAD", "../.git/refs/heads", "../.git/index"] {
        println!("cargo:rerun-if-changed={p}");
    }
}
