//! The dashboard in a real browser: `rover-demo` serves it, headless Chromium
//! (driven over WebDriver by chromedriver) loads it, and the test checks that
//! the rover appears, the view updates (two screenshots differ), the link
//! panel shows numbers, and the STOP button reaches the rover: its log drive
//! records an `OperatorStop` stop. The last screenshot is kept as an
//! artefact (`target/tmp/dashboard.png`) and checked not to be blank.
//!
//! Needs Debian's `chromium` and `chromium-driver` (`.ci/run` installs them).
//! Without them the test says so and passes, unless `REQUIRE_BROWSER=1`
//! (set by `.ci/run`), where a missing browser fails it.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

/// Kills the child when the test ends, however it ends.
struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Polls `f` until it gives Some, or panics naming `what` after `limit`.
fn wait_for<T>(what: &str, limit: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t0.elapsed() < limit, "timed out after {limit:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// A WebDriver session (the W3C protocol, JSON over HTTP).
struct Browser {
    base: String,
    session: String,
}

impl Browser {
    fn post(&self, path: &str, body: Value) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let r: Value = ureq::post(&url).send_json(body).unwrap_or_else(|e| panic!("POST {url}: {e}")).into_json().unwrap();
        r["value"].clone()
    }
    fn get(&self, path: &str) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let r: Value = ureq::get(&url).call().unwrap_or_else(|e| panic!("GET {url}: {e}")).into_json().unwrap();
        r["value"].clone()
    }
    fn script(&self, js: &str) -> Value {
        self.post("/execute/sync", json!({ "script": js, "args": [] }))
    }
    fn screenshot(&self) -> Vec<u8> {
        use base64::Engine;
        let b64 = self.get("/screenshot");
        base64::engine::general_purpose::STANDARD.decode(b64.as_str().expect("screenshot is base64")).unwrap()
    }
    fn click(&self, css: &str) {
        let el = self.post("/element", json!({ "using": "css selector", "value": css }));
        let id = el.as_object().and_then(|o| o.values().next()).and_then(Value::as_str).unwrap_or_else(|| panic!("no element {css}: {el}")).to_string();
        self.post(&format!("/element/{id}/click"), json!({}));
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = ureq::delete(&format!("{}/session/{}", self.base, self.session)).call();
    }
}

/// Distinct colours and the spread of brightness of a PNG: a blank page has
/// one colour and no spread.
fn png_variety(png_bytes: &[u8]) -> (usize, f64) {
    let decoder = png::Decoder::new(std::io::Cursor::new(png_bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    let px = &buf[..info.buffer_size()];
    let mut colours = std::collections::HashSet::new();
    let (mut sum, mut sum2, mut n) = (0f64, 0f64, 0f64);
    for p in px.chunks(channels) {
        colours.insert(p[..3.min(channels)].to_vec());
        let l = p[..3.min(channels)].iter().map(|&v| v as f64).sum::<f64>() / 3.0;
        sum += l;
        sum2 += l * l;
        n += 1.0;
    }
    let mean = sum / n;
    (colours.len(), (sum2 / n - mean * mean).max(0.0).sqrt())
}

fn drive_log_has_operator_stop(log: &Path) -> bool {
    std::fs::read_to_string(log).unwrap_or_default().lines().any(|l| {
        serde_json::from_str::<Value>(l).is_ok_and(|v| v["reason"] == "OperatorStop" && v["linear_mps"] == 0.0 && v["angular_radps"] == 0.0)
    })
}

#[test]
fn the_dashboard_shows_the_rover_live_and_its_stop_button_stops_it() {
    if !(Path::new(CHROMIUM).exists() && Path::new(CHROMEDRIVER).exists()) {
        assert!(std::env::var("REQUIRE_BROWSER").as_deref() != Ok("1"), "REQUIRE_BROWSER=1 but {CHROMIUM} or {CHROMEDRIVER} is missing");
        eprintln!("skipped: {CHROMIUM} and {CHROMEDRIVER} are needed (apt-get install chromium chromium-driver)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let drive_log = dir.path().join("drive.jsonl");
    // Real time, so the page has a rover to watch for a while; not headless, so
    // the dashboard is served; stdout is a pipe, so the live view prints lines.
    let mut demo = Command::new(env!("CARGO_BIN_EXE_rover-demo"))
        .args(["--world", "indoor_three", "--resolution", "424x240", "--duration", "120", "--dashboard", "127.0.0.1:0", "--drive-log"])
        .arg(&drive_log)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = demo.stderr.take().unwrap();
    let _demo = Killed(demo);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(url) = line.strip_prefix("dashboard ") {
                let _ = tx.send(url.trim().to_string());
            }
        }
    });
    let url = rx.recv_timeout(Duration::from_secs(60)).expect("the demo prints its dashboard URL on stderr");

    let port = free_port();
    let driver = Command::new(CHROMEDRIVER).arg(format!("--port={port}")).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let _driver = Killed(driver);
    let base = format!("http://127.0.0.1:{port}");
    wait_for("chromedriver", Duration::from_secs(30), || ureq::get(&format!("{base}/status")).call().ok());
    let profile = dir.path().join("chromium-profile");
    let caps = json!({ "capabilities": { "alwaysMatch": {
        "browserName": "chrome",
        "goog:chromeOptions": { "binary": CHROMIUM, "args": [
            "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--window-size=1400,1000", format!("--user-data-dir={}", profile.display()),
        ] }
    } } });
    let created: Value = ureq::post(&format!("{base}/session")).send_json(caps).expect("chromedriver starts a session").into_json().unwrap();
    let session = created["value"]["sessionId"].as_str().unwrap_or_else(|| panic!("no session: {created}")).to_string();
    let browser = Browser { base, session };
    browser.post("/url", json!({ "url": url }));

    // The rover appears and is selected.
    wait_for("the rover on the page", Duration::from_secs(60), || {
        let v = browser.script("return [document.body.dataset.rovers, document.getElementById('selected-rover').textContent]");
        (v[0] == "1" && v[1] == "sim-rover").then_some(())
    });
    // The link panel shows numbers once frames flow.
    let field = |name: &str| -> Option<f64> {
        let v = browser.script(&format!("const e = document.querySelector('[data-field={name}]'); return e ? e.textContent : null"));
        v.as_str().and_then(|s| s.trim().parse::<f64>().ok())
    };
    wait_for("fps and latency in the link panel", Duration::from_secs(60), || {
        (field("fps").is_some_and(|f| f > 0.0) && field("latency_p99_ms").is_some() && field("frames_processed").is_some_and(|n| n > 0.0)).then_some(())
    });
    assert!(field("rtt_ms").is_some(), "RTT is not a number");

    // The view updates: two screenshots a second apart differ.
    let frames0: u64 = browser.script("return Number(document.body.dataset.frames)").as_f64().unwrap() as u64;
    let shot1 = browser.screenshot();
    std::thread::sleep(Duration::from_millis(1500));
    let shot2 = browser.screenshot();
    let frames1: u64 = browser.script("return Number(document.body.dataset.frames)").as_f64().unwrap() as u64;
    assert!(frames1 >= frames0 + 10, "the page got {} snapshots in 1.5 s (10 Hz expected)", frames1 - frames0);
    assert_ne!(shot1, shot2, "the page did not change in 1.5 s");
    let artefact = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    std::fs::write(&artefact, &shot2).unwrap();
    let (colours, spread) = png_variety(&shot2);
    assert!(colours > 50 && spread > 5.0, "screenshot looks blank: {colours} colours, brightness spread {spread:.1} ({})", artefact.display());
    eprintln!("screenshot: {} ({colours} colours)", artefact.display());

    // STOP reaches the rover: its drive records a commanded operator stop.
    assert!(!drive_log_has_operator_stop(&drive_log), "an operator stop before the button was pressed");
    browser.click("#stop-btn");
    wait_for("an OperatorStop in the rover's drive log", Duration::from_secs(15), || drive_log_has_operator_stop(&drive_log).then_some(()));
    wait_for("the page's OPERATOR STOP banner", Duration::from_secs(10), || {
        let v = browser.script("const b = document.getElementById('operator-stop-banner'); return b ? (!b.hidden && getComputedStyle(b).display !== 'none') : null");
        (v == true).then_some(())
    });
}
