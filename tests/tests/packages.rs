//! The .deb packages (`scripts/build-debs.sh`, cargo-deb) and the deploy
//! script (`scripts/deploy-rover.sh`).
//!
//! The packages are built once per run from this build's binaries (the dev
//! profile, `--no-build`): their file lists, control fields and maintainer
//! scripts are checked with `dpkg-deb`. Installing them (`dpkg -i`, then the
//! installed binaries check their configs, then removal and purge) changes
//! the machine, so it runs only where `ROVER_TEST_DPKG_INSTALL=1` says so (CI).
//! Without cargo-deb these tests skip, except on CI (`CI` set), where they fail.
//!
//! The deploy script is run for real into a local root (`--local-root`): the
//! package unpacked there, the agent started from it, and the rover seen
//! connected on a real station's dashboard. The ssh path is checked by its
//! dry run (no other host is ever a target here).

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

use integration_tests::{send_signal, wait_for, workspace_bin};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn run_ok(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(o.status.success(), "{cmd:?} failed: {}", text(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The two packages, built once per test process; None (skip) without cargo-deb off CI.
fn debs() -> Option<&'static (PathBuf, PathBuf)> {
    static DEBS: OnceLock<Option<(PathBuf, PathBuf)>> = OnceLock::new();
    DEBS.get_or_init(|| {
        let has = Command::new("cargo").args(["deb", "--version"]).output().is_ok_and(|o| o.status.success());
        if !has {
            assert!(std::env::var("CI").is_err(), "cargo-deb is missing on CI (.ci/run installs it)");
            eprintln!("skipped: no cargo-deb (cargo install cargo-deb --locked)");
            return None;
        }
        // Make sure the binaries the packages take are this build's (panics with a hint if not built).
        workspace_bin("rover-agent");
        workspace_bin("ground-station");
        let out = repo().join("target/tmp/debs");
        let _ = std::fs::remove_dir_all(&out);
        run_ok(Command::new("bash").arg(repo().join("scripts/build-debs.sh")).args(["--profile", "dev", "--no-build", "--fast", "--out"]).arg(&out));
        let find = |pkg: &str| {
            std::fs::read_dir(&out)
                .unwrap()
                .map(|e| e.unwrap().path())
                .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(&format!("{pkg}_")))
                .unwrap_or_else(|| panic!("no {pkg} .deb in {}", out.display()))
        };
        Some((find("rover-agent"), find("ground-station")))
    })
    .as_ref()
}

/// `dpkg-deb -c`: the packaged paths, without the leading `.`.
fn contents(deb: &Path) -> Vec<String> {
    run_ok(Command::new("dpkg-deb").arg("-c").arg(deb)).lines().filter_map(|l| l.split_whitespace().nth(5)).map(|p| p.trim_start_matches('.').to_string()).collect()
}

fn field(deb: &Path, name: &str) -> String {
    run_ok(Command::new("dpkg-deb").args(["-f"]).arg(deb).arg(name)).trim().to_string()
}

/// The maintainer scripts, unpacked (`dpkg-deb -e`).
fn control_file(deb: &Path, name: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    run_ok(Command::new("dpkg-deb").arg("-e").arg(deb).arg(dir.path().join("c")));
    std::fs::read_to_string(dir.path().join("c").join(name)).unwrap_or_else(|e| panic!("{}: no {name}: {e}", deb.display()))
}

#[test]
fn the_packages_carry_binary_unit_configs_rules_docs_and_no_keys() {
    let Some((rover, station)) = debs() else { return };
    for (deb, pkg, extra) in [
        (rover, "rover-agent", &["/usr/lib/udev/rules.d/99-rover.rules", "/usr/lib/sysctl.d/99-rover-agent-link.conf", "/usr/share/doc/rover-agent/examples/rover.toml"][..]),
        (station, "ground-station", &["/usr/lib/sysctl.d/99-ground-station-link.conf", "/usr/share/doc/ground-station/examples/station.toml"][..]),
    ] {
        let files = contents(deb);
        let has = |want: &str| files.iter().any(|f| f == want);
        let unit = format!("{pkg}.service");
        assert!(files.iter().any(|f| f.ends_with(&format!("/systemd/system/{unit}"))), "{pkg}: no unit in {files:?}");
        let want = [
            format!("/usr/bin/{pkg}"),
            format!("/usr/share/man/man1/{pkg}.1.gz"),
            format!("/usr/share/bash-completion/completions/{pkg}"),
            format!("/usr/share/zsh/vendor-completions/_{pkg}"),
            format!("/usr/share/fish/vendor_completions.d/{pkg}.fish"),
            format!("/usr/share/doc/{pkg}/copyright"),
            format!("/usr/share/doc/{pkg}/README.deploy.md"),
        ];
        for w in want.iter().map(String::as_str).chain(extra.iter().copied()) {
            assert!(has(w), "{pkg}: {w} missing from {files:?}");
        }
        // Keys and certificates come from pairing, never from a package; nothing in /etc
        // either (no conffile to fight the deploy's rover.toml on upgrade).
        for f in &files {
            assert!(!f.ends_with(".key") && !f.ends_with(".pem"), "{pkg} carries a key or certificate: {f}");
            assert!(!f.starts_with("/etc/") || f == "/etc/", "{pkg} installs into /etc: {f}");
        }
        assert_eq!(field(deb, "Package"), pkg);
        assert_eq!(field(deb, "Architecture"), "amd64");
        let depends = field(deb, "Depends");
        assert!(depends.contains("adduser"), "{pkg}: Depends {depends:?}");
        // The user, the config folder, the unit enabled (not started: it is not paired yet).
        let postinst = control_file(deb, "postinst");
        assert!(postinst.contains(&format!("adduser --system --group --no-create-home --home /nonexistent --quiet {pkg}")), "{pkg} postinst:\n{postinst}");
        assert!(postinst.contains(&format!("install -d -o root -g {pkg} -m 0750 /etc/{pkg}")), "{pkg} postinst:\n{postinst}");
        assert!(postinst.contains(&format!("deb-systemd-helper enable '{unit}'")) || postinst.contains(&format!("deb-systemd-helper enable {unit}")), "{pkg} postinst does not enable the unit:\n{postinst}");
        assert!(!postinst.contains("#DEBHELPER#"), "{pkg}: the debhelper snippets were not substituted");
        let prerm = control_file(deb, "prerm");
        assert!(prerm.contains(&unit) && prerm.contains("stop"), "{pkg} prerm does not stop the unit:\n{prerm}");
        let postrm = control_file(deb, "postrm");
        assert!(postrm.contains(&format!("rmdir --ignore-fail-on-non-empty /etc/{pkg}")), "{pkg} postrm:\n{postrm}");
    }
    // The station's binary is plain Rust: dpkg-shlibdeps names libc.
    assert!(field(station, "Depends").contains("libc6"), "{}", field(station, "Depends"));
    // The agent's unit as packaged is the one in deploy/, with its watchdog and motor stop.
    let dir = tempfile::tempdir().unwrap();
    run_ok(Command::new("dpkg-deb").arg("-x").arg(rover).arg(dir.path()));
    let unit = ["usr/lib/systemd/system", "lib/systemd/system"].iter().map(|d| dir.path().join(d).join("rover-agent.service")).find(|p| p.exists()).unwrap();
    assert_eq!(std::fs::read_to_string(unit).unwrap(), std::fs::read_to_string(repo().join("deploy/rover-agent.service")).unwrap());
    // The man page and completions are the binary's own.
    let man = run_ok(Command::new("sh").arg("-c").arg(format!("gzip -dc {}", dir.path().join("usr/share/man/man1/rover-agent.1.gz").display())));
    assert!(man.contains("calibrate-mount") && man.contains(".TH"), "man page: {}", &man[..man.len().min(300)]);
}

/// Pairs in `dir` with `gs` (a ground-station binary): the station's config
/// (loopback, free ports for the dashboard) and the rover's folder.
fn pair(gs: &Path, dir: &Path, rover_id: &str, station_addr: &str) -> PathBuf {
    run_ok(Command::new(gs).args(["pair", "--rover-id", rover_id, "--station-addr", station_addr, "--out"]).arg(dir.join("pairing")));
    let station = dir.join("station.toml");
    let text = std::fs::read_to_string(&station).unwrap().replace("listen = \"0.0.0.0:", "listen = \"127.0.0.1:");
    std::fs::write(&station, text + "\n[dashboard]\nlisten = \"127.0.0.1:0\"\n\n[foxglove]\nenabled = false\n").unwrap();
    station
}

#[test]
fn dpkg_installs_and_removes_both_packages_and_the_installed_binaries_check_their_configs() {
    if std::env::var("ROVER_TEST_DPKG_INSTALL").as_deref() != Ok("1") {
        eprintln!("skipped: installs packages on this machine (ROVER_TEST_DPKG_INSTALL=1 runs it; CI does)");
        return;
    }
    let Some((rover, station)) = debs() else { return };
    // A machine that has them from an earlier run starts clean.
    let _ = Command::new("dpkg").args(["--purge", "rover-agent", "ground-station"]).output();
    run_ok(Command::new("dpkg").arg("-i").arg(rover).arg(station));
    for pkg in ["rover-agent", "ground-station"] {
        let status = run_ok(Command::new("dpkg-query").args(["-W", "-f", "${Status}", pkg]));
        assert_eq!(status, "install ok installed", "{pkg}");
        let version = run_ok(Command::new(format!("/usr/bin/{pkg}")).arg("--version"));
        assert!(version.starts_with(pkg), "{version}");
        // The service user exists, owns nothing but reads its config folder.
        run_ok(Command::new("id").arg(pkg));
        let stat = run_ok(Command::new("stat").args(["-c", "%U:%G %a"]).arg(format!("/etc/{pkg}")));
        assert_eq!(stat.trim(), format!("root:{pkg} 750"));
        // The installed unit verifies against the installed binary.
        let unit = ["/usr/lib/systemd/system", "/lib/systemd/system"].iter().map(|d| Path::new(d).join(format!("{pkg}.service"))).find(|p| p.exists()).expect("unit installed");
        let o = Command::new("systemd-analyze").args(["verify", "--man=no"]).arg(&unit).output().unwrap();
        assert!(o.status.success(), "{}: {}", unit.display(), text(&o));
    }
    assert!(run_ok(Command::new("id").args(["-nG", "rover-agent"])).split_whitespace().any(|g| g == "dialout"), "rover-agent not in dialout");
    // The installed binaries accept the configs pairing writes and the shipped examples.
    let dir = tempfile::tempdir().unwrap();
    let station_toml = pair(Path::new("/usr/bin/ground-station"), dir.path(), "rover-1", "127.0.0.1:4433");
    run_ok(Command::new("/usr/bin/ground-station").args(["serve", "--check-config", "--config"]).arg(&station_toml));
    let rover_toml = dir.path().join("pairing/rovers/rover-1/rover.toml");
    run_ok(Command::new("/usr/bin/rover-agent").args(["run", "--check-config", "--camera", "synthetic", "--drive", "log", "-", "--config"]).arg(&rover_toml));
    // The examples, with the pairing files where their TLS paths point (beside the config).
    std::fs::create_dir_all(dir.path().join("ex/certs")).unwrap();
    for f in ["rover.pem", "rover.key", "ca.pem"] {
        std::fs::copy(dir.path().join("pairing/rovers/rover-1").join(f), dir.path().join("ex/certs").join(f)).unwrap();
    }
    std::fs::copy("/usr/share/doc/rover-agent/examples/rover.toml", dir.path().join("ex/rover.toml")).unwrap();
    run_ok(Command::new("/usr/bin/rover-agent").args(["run", "--check-config", "--camera", "synthetic", "--drive", "log", "-", "--config"]).arg(dir.path().join("ex/rover.toml")));
    std::fs::copy("/usr/share/doc/ground-station/examples/station.toml", dir.path().join("station-example.toml")).unwrap();
    run_ok(Command::new("/usr/bin/ground-station").args(["serve", "--check-config", "--config"]).arg(dir.path().join("station-example.toml")));

    // Removal leaves the config folders (the operator's keys may be there); purge drops them when empty.
    std::fs::write("/etc/rover-agent/rover.key", "operator's key").unwrap();
    run_ok(Command::new("dpkg").args(["--purge", "rover-agent", "ground-station"]));
    assert!(!Path::new("/usr/bin/rover-agent").exists() && !Path::new("/usr/bin/ground-station").exists());
    assert!(Path::new("/etc/rover-agent/rover.key").exists(), "purge deleted the operator's key");
    assert!(!Path::new("/etc/ground-station").exists(), "the empty config folder stayed after purge");
    std::fs::remove_dir_all("/etc/rover-agent").unwrap();
}

#[test]
fn deploy_dry_run_prints_every_step_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let pairing = dir.path().join("pairing");
    let o = Command::new("bash")
        .arg(repo().join("scripts/deploy-rover.sh"))
        .args(["--target", "pi@rover.invalid", "--station-addr", "192.168.4.2:4433", "--rover-id", "rover-9", "--dry-run", "--ssh-option", "BatchMode=yes", "--pairing"])
        .arg(&pairing)
        .output()
        .unwrap();
    let out = text(&o);
    assert!(o.status.success(), "{out}");
    for step in ["1 build", "2 pair", "3 copy", "4 install", "5 check", "6 restart", "7 verify"] {
        assert!(out.contains(&format!("== {step}")), "no step {step}:\n{out}");
    }
    for cmd in [
        "build-debs.sh",
        &format!("pair --out {} --rover-id rover-9 --station-addr 192.168.4.2:4433", pairing.display()),
        "scp -q -o BatchMode=yes",
        "pi@rover.invalid:rover-deploy-rover-9/",
        "sudo dpkg -i rover-deploy-rover-9/",
        "sudo install -o root -g rover-agent -m 0640",
        "/usr/bin/rover-agent run --config /etc/rover-agent/rover.toml --camera realsense --drive serial /dev/ttyACM0 --check-config",
        "sudo systemctl restart rover-agent",
        "systemctl is-active rover-agent",
        "to show rover-9 connected",
        "dry run: nothing was done",
    ] {
        assert!(out.contains(cmd), "no {cmd:?} in:\n{out}");
    }
    assert!(!pairing.exists(), "a dry run paired");

    // Bad invocations name the problem and run nothing.
    for (args, want) in [
        (&["--station-addr", "1.2.3.4:1"][..], "--target USER@HOST or --local-root DIR"),
        (&["--target", "a@b", "--local-root", "/tmp/x", "--station-addr", "1.2.3.4:1"][..], "exclude each other"),
        (&["--target", "a@b"][..], "--station-addr IP:PORT is required"),
        (&["--target", "a@b", "--station-addr", "nowhere"][..], "--station-addr nowhere: expected IP:PORT"),
        (&["--target", "a@b", "--station-addr", "1.2.3.4:1", "--rover-id", "Rover_1"][..], "--rover-id Rover_1"),
        (&["--target", "a@b", "--station-addr", "1.2.3.4:1", "--deb", "/no/such.deb"][..], "--deb /no/such.deb: no such file"),
        (&["--bogus"][..], "unknown argument --bogus"),
    ] {
        let o = Command::new("bash").arg(repo().join("scripts/deploy-rover.sh")).args(args).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        assert!(text(&o).contains(want), "{args:?}: {}", text(&o));
    }
}

#[test]
fn deploy_to_a_local_root_brings_the_rover_to_a_real_station() {
    let Some((rover_deb, _)) = debs() else { return };
    let dir = tempfile::tempdir().unwrap();
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let gs = workspace_bin("ground-station");
    // The station, paired first (its CA), then running with its dashboard on a free port.
    let station_toml = pair(&gs, dir.path(), "station-only", &addr);
    let mut station = Command::new(&gs).args(["serve", "--config"]).arg(&station_toml).env("RUST_LOG", "warn").stdout(Stdio::piped()).spawn().unwrap();
    let mut lines = std::io::BufReader::new(station.stdout.take().unwrap()).lines();
    let dashboard = lines.by_ref().map_while(Result::ok).find_map(|l| l.strip_prefix("dashboard ").map(str::to_string)).expect("serve printed its dashboard");
    std::thread::spawn(move || lines.for_each(drop));

    let root = dir.path().join("board");
    let drive_log = root.join("drive.jsonl");
    let o = Command::new("bash")
        .arg(repo().join("scripts/deploy-rover.sh"))
        .args(["--local-root"])
        .arg(&root)
        .args(["--station-addr", &addr, "--rover-id", "rover-3", "--dashboard", &dashboard, "--wait-s", "60", "--deb"])
        .arg(rover_deb)
        .arg("--pairing")
        .arg(dir.path().join("pairing"))
        .arg("--ground-station")
        .arg(&gs)
        .arg("--local-run-args")
        .arg(format!("--camera synthetic --drive log {}", drive_log.display()))
        .output()
        .unwrap();
    let out = text(&o);
    let pid = std::fs::read_to_string(root.join("run/rover-agent.pid")).ok().and_then(|p| p.trim().parse::<u32>().ok());
    let agent_log = std::fs::read_to_string(root.join("var/log/rover-agent.log")).unwrap_or_default();
    if let Some(pid) = pid {
        send_signal(pid, "TERM");
    }
    station.kill().ok();
    station.wait().ok();
    assert!(o.status.success(), "{out}\nagent log:\n{agent_log}");
    assert!(out.contains("rover rover-3 is connected to station"), "{out}");
    // What was deployed: the package's files and the rover's own pairing, keys not world-readable.
    assert!(root.join("usr/bin/rover-agent").exists() && root.join("usr/share/man/man1/rover-agent.1.gz").exists());
    let toml = std::fs::read_to_string(root.join("etc/rover-agent/rover.toml")).unwrap();
    assert!(toml.contains("rover_id = \"rover-3\"") && toml.contains(&format!("station = \"{addr}\"")), "{toml}");
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(root.join("etc/rover-agent/rover.key")).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o640, "rover.key mode {mode:o}");
    // The agent drove on the station's commands, and its SIGTERM ended in a stop.
    let pid = pid.expect("the deploy wrote the agent's pid");
    // Gone, or a zombie nobody has reaped yet (it was the script's child, not ours).
    let exited = || std::fs::read_to_string(format!("/proc/{pid}/stat")).map_or(true, |s| s.rsplit(')').next().is_some_and(|r| r.trim_start().starts_with('Z')));
    wait_for(Duration::from_secs(10), || exited().then_some(())).expect("the agent exited on SIGTERM");
    let lines = integration_tests::log_lines(&drive_log);
    assert!(lines.iter().any(|l| l.command_sequence.is_some()), "no command from the station reached the drive");
    assert_eq!(lines.last().map(|l| (l.linear_mps, l.angular_radps)), Some((0.0, 0.0)), "the agent did not end stopped");
}
