//! Test support for the end-to-end tests in `tests/tests/`: pairing in a temp
//! dir, a frame processor that exercises the real decode path, the station
//! child process, log-drive readers and the UDP impairment relay.

pub mod fuzz;
pub mod relay;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ground_station::link::pairing::{pair, Paired};
use ground_station::link::{ProcessorFactory, ServerConfig};
use ground_station::processor::{Decision, FrameContext, FrameProcessor, ProcessError};
use protocol::messages::{CloudFrame, SteerReason, Twist};
use rover_agent::drive::log::{read_log, LogLine};
use rover_agent::link::AgentConfig;
use rover_agent::source::synthetic::{SyntheticParams, SyntheticSource};
use rover_agent::source::{FrameSource, Pacing};

/// The speed [`DecodeProcessor`] commands for a frame: a function of the frame
/// sequence, so a test can tell from the drive log which frame a command answers.
pub fn speed_for_frame(sequence: u64) -> f32 {
    0.2 + (sequence % 8) as f32 * 0.01
}

/// Decodes every frame with the real codec and commands [`speed_for_frame`].
/// Stands in for the detection pipeline so link tests test the link, and stay
/// fast on 2 CI cores; garbage payloads fail here exactly as in production.
pub struct DecodeProcessor {
    /// Extra time per frame, to emulate a slow pipeline.
    pub delay: Duration,
}

impl FrameProcessor for DecodeProcessor {
    fn process(&mut self, frame: &CloudFrame, ctx: &FrameContext) -> Result<Decision, ProcessError> {
        let t = Instant::now();
        let depth = protocol::depth_codec::decode_frame(frame, ctx.hello.depth_unit_m)
            .map_err(|e| ProcessError::BadFrame { sequence: frame.sequence, detail: e.to_string() })?;
        let valid = depth.data.iter().filter(|&&d| d != 0).count();
        std::thread::sleep(self.delay);
        Ok(Decision {
            twist: Twist { linear_mps: speed_for_frame(frame.sequence), angular_radps: 0.0 },
            reason: if valid > 0 { SteerReason::Clear } else { SteerReason::NoGround },
            obstacles: 0,
            processing_ms: t.elapsed().as_secs_f32() * 1000.0,
            view: None,
        })
    }
}

/// A factory of [`DecodeProcessor`]s.
pub fn decode_factory(delay: Duration) -> ProcessorFactory {
    Arc::new(move |_hello| Box::new(DecodeProcessor { delay }) as Box<dyn FrameProcessor>)
}

/// Pairs a station and `rover_id` in `dir` (CA created on first use).
pub fn pair_in(dir: &Path, rover_id: &str) -> Paired {
    pair(dir, "station", rover_id).expect("pairing")
}

/// A station config on an ephemeral loopback port.
pub fn station_config(p: &Paired) -> ServerConfig {
    let mut c = ServerConfig::new(p.station.clone());
    c.listen = "127.0.0.1:0".parse().unwrap();
    c
}

/// An agent config for `rover_id` pointed at `station`.
pub fn agent_config(p: &Paired, rover_id: &str, station: std::net::SocketAddr) -> AgentConfig {
    AgentConfig::new(rover_id, station, p.rover.clone())
}

/// The synthetic D435-like source at real-time pacing.
pub fn synthetic(width: u32, height: u32, fps: f32, frames: Option<u64>) -> Box<dyn FrameSource> {
    Box::new(
        SyntheticSource::new(SyntheticParams { width, height, fps, frames, seed: 1, pacing: Pacing::RealTime })
            .expect("synthetic params"),
    )
}

/// The synthetic D435-like camera with its frames rendered before the run:
/// `distinct` frames, then cycled at real-time pacing. Rendering one 848×480
/// frame costs ~10 ms of CPU, which on this 2-core machine competes with the
/// link being measured; a real D435 computes depth on the camera.
pub fn prerendered(width: u32, height: u32, fps: f32, frames: u64, distinct: u64) -> Box<dyn FrameSource> {
    let mut src = SyntheticSource::new(SyntheticParams { width, height, fps, frames: Some(distinct.max(1)), seed: 1, pacing: Pacing::AsFastAsPossible })
        .expect("synthetic params");
    let info = src.info();
    let mut cycle = vec![];
    while let Some(f) = src.next_frame().expect("synthetic frame") {
        cycle.push(f);
    }
    Box::new(Prerendered { info, cycle, next: 0, frames, start: None })
}

struct Prerendered {
    info: rover_agent::source::SourceInfo,
    cycle: Vec<rover_agent::source::Frame>,
    next: u64,
    frames: u64,
    start: Option<Instant>,
}

impl FrameSource for Prerendered {
    fn info(&self) -> rover_agent::source::SourceInfo {
        self.info.clone()
    }

    fn next_frame(&mut self) -> Result<Option<rover_agent::source::Frame>, rover_agent::source::SourceError> {
        if self.next >= self.frames {
            return Ok(None);
        }
        let fps = self.info.fps.unwrap_or(30.0) as f64;
        let due = Duration::from_secs_f64(self.next as f64 / fps);
        let start = *self.start.get_or_insert_with(Instant::now);
        if let Some(w) = (start + due).checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        let mut f = self.cycle[(self.next % self.cycle.len() as u64) as usize].clone();
        f.sequence = self.next;
        f.capture_us = due.as_micros() as u64;
        self.next += 1;
        Ok(Some(f))
    }
}

/// Reads the log drive's file (empty if not yet written).
pub fn log_lines(path: &Path) -> Vec<LogLine> {
    if !path.exists() {
        return vec![];
    }
    read_log(path).expect("log drive output parses")
}

/// The multi-thread runtime (2 workers) the link tests run station and agent on.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

/// The `p` quantile (0..=1, nearest rank) of `v`, sorting it; NaN when empty.
pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    ground_station::live::percentile(v, p)
}

/// Sends `kill -SIG` to process `pid`.
pub fn send_signal(pid: u32, sig: &str) {
    let ok = Command::new("kill").arg(format!("-{sig}")).arg(pid.to_string()).status().unwrap().success();
    assert!(ok, "kill -{sig} {pid} failed");
}

/// Polls `f` until it returns Some or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() > end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Microseconds since the Unix epoch (the log drive's `unix_us` clock).
pub fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64
}

/// The station as a child process (`test-station` bin), so tests can SIGKILL,
/// SIGSTOP and SIGCONT a real station.
pub struct StationProcess {
    pub child: Child,
    pub addr: std::net::SocketAddr,
}

impl StationProcess {
    /// Starts `bin` with `config` (TOML, `[link]` table) and waits for its "listening" line.
    pub fn spawn(bin: &Path, config: &Path) -> StationProcess {
        Self::spawn_with_env(bin, config, &[])
    }

    /// [`StationProcess::spawn`] with extra environment variables.
    pub fn spawn_with_env(bin: &Path, config: &Path, env: &[(&str, String)]) -> StationProcess {
        use std::io::BufRead;
        let mut child = Command::new(bin)
            .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
            .arg(config)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn station");
        let stdout = child.stdout.take().unwrap();
        let mut lines = std::io::BufReader::new(stdout).lines();
        let addr = loop {
            let line = lines.next().expect("station exited before listening").expect("read station stdout");
            if let Some(a) = line.strip_prefix("listening ") {
                break a.trim().parse().expect("address");
            }
        };
        // Keep draining stdout so the child never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        StationProcess { child, addr }
    }

    pub fn signal(&self, sig: &str) {
        send_signal(self.child.id(), sig);
    }

    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for StationProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The rover agent as a child process (`test-rover` bin: `rover-agent run`),
/// so tests can signal it and read its drive log.
pub struct RoverProcess {
    pub child: Child,
}

impl RoverProcess {
    /// Starts `bin` with `config`, the synthetic camera at 424×240 and the log drive into `log`.
    pub fn spawn(bin: &Path, config: &Path, log: &Path, env: &[(&str, String)]) -> RoverProcess {
        Self::spawn_with_stderr(bin, config, log, env, Stdio::inherit())
    }

    /// [`RoverProcess::spawn`] with its stderr (the agent's log) sent to `stderr`.
    pub fn spawn_with_stderr(bin: &Path, config: &Path, log: &Path, env: &[(&str, String)], stderr: Stdio) -> RoverProcess {
        let mut cmd = Command::new(bin);
        cmd.arg("--config").arg(config).args(["--camera", "synthetic", "--drive", "log"]).arg(log);
        cmd.stdout(Stdio::null()).stderr(stderr);
        for (k, v) in env {
            cmd.env(k, v);
        }
        RoverProcess { child: cmd.spawn().expect("spawn rover") }
    }

    pub fn signal(&self, sig: &str) {
        send_signal(self.child.id(), sig);
    }

    /// Waits up to `timeout` for the process to exit; its status, or None (then it is killed).
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let r = wait_for(timeout, || self.child.try_wait().ok().flatten());
        if r.is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        r
    }
}

impl Drop for RoverProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Writes a rover TOML for `rover_id` of `p` pointed at `station`; returns its path.
pub fn write_rover_toml(dir: &Path, p: &Paired, rover_id: &str, station: std::net::SocketAddr) -> PathBuf {
    let path = dir.join(format!("{rover_id}.toml"));
    let text = format!(
        "[link]\nrover_id = \"{rover_id}\"\nstation = \"{station}\"\n[link.tls]\nca_cert = {:?}\ncert = {:?}\nkey = {:?}\n",
        p.rover.ca_cert, p.rover.cert, p.rover.key
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// Watchdog stop latency as the spec states it, on the rover's own clock:
/// from the arrival of the last command applied before the first stop at or
/// after `after_unix_us` (the first log line carrying its sequence) to that
/// stop. Returns (latency µs, the stop line); panics if there is no stop.
pub fn stop_latency_us(lines: &[LogLine], after_unix_us: u64) -> (u64, LogLine) {
    let i = lines
        .iter()
        .position(|l| l.unix_us >= after_unix_us && l.linear_mps == 0.0 && l.state != Some(protocol::messages::DriveState::Driving))
        .unwrap_or_else(|| panic!("no stop after {after_unix_us}; last lines: {:?}", lines.iter().rev().take(3).collect::<Vec<_>>()));
    let stop = lines[i].clone();
    let last = lines[..i].iter().rposition(|l| l.command_sequence.is_some()).expect("a command applied before the stop");
    let seq = lines[last].command_sequence;
    // Its arrival: the first of the consecutive lines re-applying it (sequences
    // restart on every connection, so an earlier run of the same number is another command).
    let mut first = last;
    while first > 0 && lines[first - 1].command_sequence == seq {
        first -= 1;
    }
    (stop.t_us.saturating_sub(lines[first].t_us), stop)
}

/// Serialises the tests that measure real-process timing within one test
/// binary: they run alone, not beside each other.
pub fn timing_test_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Writes a station TOML for `p` listening on `listen`; returns its path.
pub fn write_station_toml(dir: &Path, p: &Paired, listen: &str) -> PathBuf {
    let path = dir.join("station.toml");
    let text = format!(
        "[link]\nlisten = \"{listen}\"\n[link.tls]\nca_cert = {:?}\ncert = {:?}\nkey = {:?}\n",
        p.station.ca_cert, p.station.cert, p.station.key
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// Wraps a source and freezes it once: after `after` frames, `next_frame`
/// blocks for `stall` (a USB camera hiccup). The stall's start (unix µs) is
/// published in `started_at`.
pub struct StallingSource {
    pub inner: Box<dyn FrameSource>,
    pub after: u64,
    pub stall: Duration,
    pub started_at: Arc<std::sync::atomic::AtomicU64>,
    delivered: u64,
}

impl StallingSource {
    pub fn new(inner: Box<dyn FrameSource>, after: u64, stall: Duration) -> Self {
        StallingSource { inner, after, stall, started_at: Default::default(), delivered: 0 }
    }
}

impl FrameSource for StallingSource {
    fn info(&self) -> rover_agent::source::SourceInfo {
        self.inner.info()
    }
    fn next_frame(&mut self) -> Result<Option<rover_agent::source::Frame>, rover_agent::source::SourceError> {
        if self.delivered == self.after {
            self.started_at.store(unix_us(), std::sync::atomic::Ordering::SeqCst);
            std::thread::sleep(self.stall);
        }
        self.delivered += 1;
        self.inner.next_frame()
    }
}

/// Records `frames` synthetic frames (width×height, 30 fps timestamps) into a
/// capture file with the rover's own recorder, and returns it opened as a
/// real-time [`rover_agent::source::ReplaySource`]: "a captured stream".
pub fn recorded_stream(dir: &Path, width: u32, height: u32, frames: u64) -> Box<dyn FrameSource> {
    use rover_agent::recording::{RecordingWriter, SyncPolicy};
    let path = dir.join("capture.rcap");
    let mut src = SyntheticSource::new(SyntheticParams { width, height, fps: 30.0, frames: Some(frames), seed: 3, pacing: Pacing::AsFastAsPossible })
        .expect("synthetic params");
    let mut w = RecordingWriter::create(&path, &src.info(), protocol::messages::CodecId::DepthLossless, SyncPolicy { every_frames: 90 }).expect("create capture");
    while let Some(f) = src.next_frame().expect("synthetic frame") {
        w.append(&f).expect("append frame");
    }
    w.finish().expect("finish capture");
    Box::new(rover_agent::source::ReplaySource::open(&path, Pacing::RealTime).expect("open capture"))
}

/// A binary of another workspace package (`ground-station`, `rover-agent`),
/// as `cargo test --workspace` builds it: beside this test's `deps/` folder.
/// Cargo's `CARGO_BIN_EXE_*` only names a package's own binaries, and these
/// tests run the real programs the user runs. `cargo test -p integration-tests`
/// alone does not rebuild them: run the workspace's tests after changing them.
pub fn workspace_bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>/deps/<test>");
    let bin = dir.join(name);
    assert!(
        bin.exists(),
        "{} not built: run the workspace's tests (`cargo test --workspace`, as scripts/test.sh does) or `cargo build -p {name}` first",
        bin.display()
    );
    bin
}
