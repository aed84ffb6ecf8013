//! The serial drive: a line protocol with a motor controller (an Arduino, a
//! Roboclaw bridge, …) over a serial port, through the `serialport` crate
//! (8N1, no flow control, the port opened exclusively).
//!
//! Agent → controller, one line per command:
//!
//! ```text
//! V <linear_mps> <angular_radps> <ttl_ms>\n
//! ```
//!
//! speeds as decimal numbers with 3 decimals, `ttl_ms` an integer: how long
//! the controller may apply this line without a newer one (`V 0.500 -0.250 250`).
//! It is the time left until the agent's own watchdog or the command's
//! expiry would stop the rover, so a controller that honours it stops at the
//! same instant even when the agent, its host or the cable dies. A stop is
//! `V 0.000 0.000 0`. The agent re-sends the current line at least every
//! `drive_interval_ms` (50 ms) while driving.
//!
//! Controller → agent, optional, one line each (at most [`MAX_FEEDBACK_LINE`] bytes):
//!
//! ```text
//! A <linear_mps> <angular_radps>\n     the twist it now applies (its acknowledgement)
//! O <x_m> <y_m> <yaw_rad>\n          wheel odometry: its pose in its own odometry frame
//! E <text>\n                           a fault (e-stop pressed, motor driver error), logged
//! ```
//!
//! Odometry reaches the station with every frame (the tracker's ego motion);
//! a controller that acknowledged once and then goes quiet is reported.
//! Anything else it sends is counted and logged, never acted on.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use protocol::messages::{Pose2D, Twist};

use super::{ApplyInfo, DriveBackend, DriveError, OdometryFeed};

/// Baud rates controllers commonly use.
pub const BAUDS: [u32; 8] = [9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600];

/// The longest controller line read; a longer one is dropped up to its newline.
pub const MAX_FEEDBACK_LINE: usize = 128;

/// Odometry older than this is not attached to frames (the controller stopped sending).
pub const ODOMETRY_MAX_AGE: Duration = Duration::from_millis(200);

/// A controller that has acknowledged and then says nothing for this long is reported.
const ACK_SILENCE: Duration = Duration::from_secs(1);

/// How long a write may block (a full output buffer) before it is an error,
/// and the reader's poll interval.
const PORT_TIMEOUT: Duration = Duration::from_millis(100);

pub fn default_baud() -> u32 {
    115200
}

/// One line from the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Feedback {
    Ack(Twist),
    Odometry(Pose2D),
    Fault(String),
}

/// Why a controller line was not understood.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FeedbackError {
    #[error("not UTF-8")]
    NotText,
    #[error("unknown line kind {0:?} (expected A, O or E)")]
    UnknownKind(String),
    #[error("{kind} takes {expected} numbers, got {got:?}")]
    Arity { kind: char, expected: usize, got: String },
    #[error("{0:?} is not a finite number")]
    BadNumber(String),
}

/// Parses one controller line (without its newline; a trailing `\r` is allowed).
pub fn parse_feedback(line: &[u8]) -> Result<Feedback, FeedbackError> {
    let text = std::str::from_utf8(line).map_err(|_| FeedbackError::NotText)?.trim_end_matches('\r');
    let (kind, rest) = text.split_once(' ').unwrap_or((text, ""));
    let numbers = |kind: char, n: usize| -> Result<Vec<f32>, FeedbackError> {
        let fields: Vec<&str> = rest.split_ascii_whitespace().collect();
        if fields.len() != n {
            return Err(FeedbackError::Arity { kind, expected: n, got: rest.to_string() });
        }
        fields
            .iter()
            .map(|f| f.parse::<f32>().ok().filter(|v| v.is_finite()).ok_or_else(|| FeedbackError::BadNumber(f.to_string())))
            .collect()
    };
    match kind {
        "A" => {
            let v = numbers('A', 2)?;
            Ok(Feedback::Ack(Twist { linear_mps: v[0], angular_radps: v[1] }))
        }
        "O" => {
            let v = numbers('O', 3)?;
            Ok(Feedback::Odometry(Pose2D { x_m: v[0], y_m: v[1], yaw_rad: v[2] }))
        }
        "E" => Ok(Feedback::Fault(rest.trim().to_string())),
        other => Err(FeedbackError::UnknownKind(other.chars().take(16).collect())),
    }
}

/// What the controller has said, as the reader thread keeps it.
#[derive(Debug, Clone, Default)]
pub struct FeedbackState {
    /// The newest acknowledgement and when it arrived.
    pub last_ack: Option<(Twist, Instant)>,
    /// The newest odometry and when it arrived.
    pub odometry: Option<(Pose2D, Instant)>,
    /// The newest fault text.
    pub last_fault: Option<String>,
    /// Lines understood, and lines not (unknown, malformed or too long).
    pub lines: u64,
    pub malformed: u64,
}

impl FeedbackState {
    fn take_line(&mut self, line: &[u8], port: &Path, log: &mut link_io::LogLimiter, started: Instant) {
        let now = Instant::now();
        match parse_feedback(line) {
            Ok(f) => {
                self.lines += 1;
                match f {
                    Feedback::Ack(t) => self.last_ack = Some((t, now)),
                    Feedback::Odometry(p) => self.odometry = Some((p, now)),
                    Feedback::Fault(text) => {
                        tracing::warn!(port = %port.display(), fault = %text, "motor controller reports a fault");
                        self.last_fault = Some(text);
                    }
                }
            }
            Err(e) => {
                self.malformed += 1;
                if let Some(suppressed) = log.allow(started.elapsed().as_micros() as u64) {
                    tracing::warn!(port = %port.display(), error = %e, suppressed, "motor controller line not understood");
                }
            }
        }
    }
}

/// Splits a byte stream into bounded lines (the reader's framing).
#[derive(Debug, Default)]
struct LineSplitter {
    buf: Vec<u8>,
    /// Inside a line that passed the limit: drop up to its newline.
    overlong: bool,
}

impl LineSplitter {
    /// Feeds bytes; calls `line` for each complete line, `overlong` for each dropped one.
    fn feed(&mut self, bytes: &[u8], mut line: impl FnMut(&[u8]), mut overlong: impl FnMut()) {
        for &b in bytes {
            if b == b'\n' {
                if self.overlong {
                    overlong();
                } else if !self.buf.is_empty() {
                    line(&self.buf);
                }
                self.buf.clear();
                self.overlong = false;
            } else if !self.overlong {
                if self.buf.len() == MAX_FEEDBACK_LINE {
                    self.overlong = true;
                    self.buf.clear();
                } else {
                    self.buf.push(b);
                }
            }
        }
    }
}

/// Writes `V` lines to the controller and reads its feedback on a thread.
pub struct SerialDrive {
    port: PathBuf,
    out: serialport::TTYPort,
    feedback: Arc<Mutex<FeedbackState>>,
    stop_reader: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
    quiet_log: link_io::LogLimiter,
    started: Instant,
}

fn err(port: &Path, detail: impl std::fmt::Display) -> DriveError {
    DriveError::Io { backend: "serial", detail: format!("{}: {detail}", port.display()) }
}

impl SerialDrive {
    /// Opens `port` (a terminal: a USB-serial adapter, a UART, a pty) at `baud`, raw 8N1.
    pub fn open(port: &Path, baud: u32) -> Result<Self, DriveError> {
        if !BAUDS.contains(&baud) {
            return Err(err(port, format!("unsupported baud {baud} (one of {BAUDS:?})")));
        }
        let name = port.to_str().ok_or_else(|| err(port, "not a UTF-8 path"))?;
        if !port.exists() {
            return Err(err(port, "no such device (is the motor controller plugged in?)"));
        }
        let out = serialport::new(name, baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(PORT_TIMEOUT)
            .open_native()
            .map_err(|e| err(port, format!("opening the serial port: {e}")))?;
        let mut input = out.try_clone_native().map_err(|e| err(port, format!("cloning the port for reading: {e}")))?;
        let feedback = Arc::new(Mutex::new(FeedbackState::default()));
        let stop_reader = Arc::new(AtomicBool::new(false));
        let started = Instant::now();
        let reader = {
            let (feedback, stop, port_path) = (feedback.clone(), stop_reader.clone(), port.to_path_buf());
            std::thread::Builder::new()
                .name("serial-read".into())
                .spawn(move || {
                    let mut split = LineSplitter::default();
                    let mut log = link_io::LogLimiter::new(5_000_000);
                    let mut buf = [0u8; 256];
                    while !stop.load(Ordering::Relaxed) {
                        match input.read(&mut buf) {
                            Ok(0) => std::thread::sleep(PORT_TIMEOUT),
                            Ok(n) => {
                                let Ok(mut st) = feedback.lock() else { return };
                                let st = &mut *st;
                                let mut overlong = 0u64;
                                split.feed(&buf[..n], |l| st.take_line(l, &port_path, &mut log, started), || overlong += 1);
                                st.malformed += overlong;
                            }
                            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                            Err(e) => {
                                // Unplugged: writes fail too, and the drive reports it there.
                                tracing::warn!(port = %port_path.display(), error = %e, "reading the motor controller failed");
                                std::thread::sleep(PORT_TIMEOUT);
                            }
                        }
                    }
                })
                .map_err(|e| err(port, format!("spawning the reader: {e}")))?
        };
        Ok(SerialDrive {
            port: port.to_path_buf(),
            out,
            feedback,
            stop_reader,
            reader: Some(reader),
            quiet_log: link_io::LogLimiter::new(5_000_000),
            started,
        })
    }

    /// What the controller has said so far.
    pub fn feedback(&self) -> FeedbackState {
        self.feedback.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

impl Drop for SerialDrive {
    fn drop(&mut self) {
        self.stop_reader.store(true, Ordering::Relaxed);
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

/// The protocol line for a twist valid for `ttl_ms` (0 for a stop).
pub fn line(twist: Twist, ttl_ms: u64) -> String {
    let ttl_ms = if twist == Twist::STOP { 0 } else { ttl_ms };
    format!("V {:.3} {:.3} {ttl_ms}\n", twist.linear_mps, twist.angular_radps)
}

/// The time-to-live of a twist applied at `now_us` (ms, rounded down: the
/// controller stops no later than the agent would). A twist without a
/// validity gets 0: apply once, stop unless renewed.
pub fn ttl_ms(info: &ApplyInfo, now_us: u64) -> u64 {
    info.valid_until_us.map_or(0, |u| u.saturating_sub(now_us) / 1000)
}

impl DriveBackend for SerialDrive {
    fn name(&self) -> &'static str {
        "serial"
    }
    fn apply(&mut self, twist: Twist, now_us: u64) -> Result<(), DriveError> {
        self.apply_with(twist, now_us, &ApplyInfo::default())
    }
    fn apply_with(&mut self, twist: Twist, now_us: u64, info: &ApplyInfo) -> Result<(), DriveError> {
        // No flush (tcdrain): the kernel has the line once write returns, and a
        // drain can block on a wedged adapter; the write itself times out.
        self.out.write_all(line(twist, ttl_ms(info, now_us)).as_bytes()).map_err(|e| err(&self.port, e))?;
        let last_ack = self.feedback.lock().ok().and_then(|s| s.last_ack.map(|(_, at)| at));
        if let Some(at) = last_ack.filter(|at| at.elapsed() > ACK_SILENCE) {
            if let Some(suppressed) = self.quiet_log.allow(self.started.elapsed().as_micros() as u64) {
                tracing::warn!(port = %self.port.display(), silent_ms = at.elapsed().as_millis() as u64, suppressed, "motor controller stopped acknowledging");
            }
        }
        Ok(())
    }
    fn odometry_feed(&self) -> Option<OdometryFeed> {
        let feedback = self.feedback.clone();
        Some(Arc::new(move || {
            let s = feedback.lock().ok()?;
            s.odometry.filter(|(_, at)| at.elapsed() <= ODOMETRY_MAX_AGE).map(|(p, _)| p)
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serialport::SerialPort;
    use std::io::BufRead;

    #[test]
    fn parses_every_feedback_kind_and_names_what_is_wrong() {
        assert_eq!(parse_feedback(b"A 0.500 -0.250"), Ok(Feedback::Ack(Twist { linear_mps: 0.5, angular_radps: -0.25 })));
        assert_eq!(parse_feedback(b"O 1.5 -2 0.25\r"), Ok(Feedback::Odometry(Pose2D { x_m: 1.5, y_m: -2.0, yaw_rad: 0.25 })));
        assert_eq!(parse_feedback(b"E estop pressed"), Ok(Feedback::Fault("estop pressed".into())));
        assert_eq!(parse_feedback(b"X 1"), Err(FeedbackError::UnknownKind("X".into())));
        assert_eq!(parse_feedback(b""), Err(FeedbackError::UnknownKind("".into())));
        assert!(matches!(parse_feedback(b"A 1"), Err(FeedbackError::Arity { kind: 'A', expected: 2, .. })));
        assert!(matches!(parse_feedback(b"O 1 2 3 4"), Err(FeedbackError::Arity { kind: 'O', expected: 3, .. })));
        assert_eq!(parse_feedback(b"A nan 0"), Err(FeedbackError::BadNumber("nan".into())));
        assert_eq!(parse_feedback(b"O 1 inf 0"), Err(FeedbackError::BadNumber("inf".into())));
        assert_eq!(parse_feedback(b"A 1e x"), Err(FeedbackError::BadNumber("1e".into())));
        assert_eq!(parse_feedback(&[b'A', b' ', 0xff]), Err(FeedbackError::NotText));
    }

    #[test]
    fn lines_are_split_bounded_and_overlong_ones_dropped_whole() {
        let mut s = LineSplitter::default();
        let (mut lines, mut dropped) = (Vec::new(), 0);
        let long = vec![b'x'; MAX_FEEDBACK_LINE + 10];
        s.feed(b"A 1 0\nO 1 ", |l| lines.push(l.to_vec()), || dropped += 1);
        s.feed(b"2 3\n\n", |l| lines.push(l.to_vec()), || dropped += 1);
        s.feed(&long, |l| lines.push(l.to_vec()), || dropped += 1);
        s.feed(b"tail of it\nA 0 0\n", |l| lines.push(l.to_vec()), || dropped += 1);
        assert_eq!(lines, vec![b"A 1 0".to_vec(), b"O 1 2 3".to_vec(), b"A 0 0".to_vec()]);
        assert_eq!(dropped, 1);
        // Exactly at the limit is still a line.
        let at = vec![b'y'; MAX_FEEDBACK_LINE];
        s.feed(&at, |l| lines.push(l.to_vec()), || dropped += 1);
        s.feed(b"\n", |l| lines.push(l.to_vec()), || dropped += 1);
        assert_eq!(lines.last().unwrap().len(), MAX_FEEDBACK_LINE);
        assert_eq!(dropped, 1);
    }

    /// A pseudo-terminal pair: the drive opens the slave by name, the test is the controller on the master.
    fn controller() -> (serialport::TTYPort, PathBuf) {
        let (master, slave) = serialport::TTYPort::pair().expect("a pty pair");
        let name = PathBuf::from(slave.name().expect("the slave's name"));
        // Keep the slave open in the background: closing the last slave fd makes the master read EIO.
        std::mem::forget(slave);
        (master, name)
    }

    #[test]
    fn writes_protocol_lines_and_reads_acks_odometry_and_faults() {
        let (mut master, name) = controller();
        let mut d = SerialDrive::open(&name, 115200).unwrap();
        let info = ApplyInfo { valid_until_us: Some(1_250_999), ..Default::default() };
        d.apply_with(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 1_000_000, &info).unwrap();
        // Late in its life the ttl shrinks; past it, 0.
        d.apply_with(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 1_200_000, &info).unwrap();
        d.apply_with(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 1_300_000, &info).unwrap();
        // A stop is 0 whatever it is told; a twist with no validity too.
        d.apply_with(Twist::STOP, 1_000_000, &info).unwrap();
        d.apply(Twist { linear_mps: 0.1, angular_radps: 0.0 }, 1).unwrap();
        master.set_timeout(Duration::from_secs(2)).unwrap();
        let mut reader = std::io::BufReader::new(master.try_clone_native().unwrap());
        let got: Vec<String> = (0..5)
            .map(|_| {
                let mut l = String::new();
                reader.read_line(&mut l).unwrap();
                l
            })
            .collect();
        assert_eq!(got, ["V 0.500 -0.250 250\n", "V 0.500 -0.250 50\n", "V 0.500 -0.250 0\n", "V 0.000 0.000 0\n", "V 0.100 0.000 0\n"]);

        // No odometry yet: frames get none.
        let feed = d.odometry_feed().unwrap();
        assert_eq!(feed(), None);
        master.write_all(b"A 0.100 0.000\r\nO 2.5 -1 0.5\nbogus line\nE motor 2 overcurrent\n").unwrap();
        let t = Instant::now();
        while d.feedback().lines + d.feedback().malformed < 4 {
            assert!(t.elapsed() < Duration::from_secs(5), "feedback not read: {:?}", d.feedback());
            std::thread::sleep(Duration::from_millis(5));
        }
        let fb = d.feedback();
        assert_eq!(fb.last_ack.map(|(t, _)| t), Some(Twist { linear_mps: 0.1, angular_radps: 0.0 }));
        assert_eq!(fb.last_fault.as_deref(), Some("motor 2 overcurrent"));
        assert_eq!((fb.lines, fb.malformed), (3, 1));
        assert_eq!(feed(), Some(Pose2D { x_m: 2.5, y_m: -1.0, yaw_rad: 0.5 }));
        // Odometry goes stale when the controller stops sending it.
        std::thread::sleep(ODOMETRY_MAX_AGE + Duration::from_millis(50));
        assert_eq!(feed(), None);
        // Dropping the drive ends its reader thread.
        drop(d);
    }

    #[test]
    fn missing_port_bad_baud_and_a_plain_file_are_errors_naming_the_port() {
        let e = SerialDrive::open(Path::new("/dev/does-not-exist"), 115200).err().unwrap().to_string();
        assert!(e.contains("/dev/does-not-exist") && e.contains("no such device"), "{e}");
        let (_master, name) = controller();
        let e = SerialDrive::open(&name, 12345).err().unwrap().to_string();
        assert!(e.contains("unsupported baud 12345"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("not-a-tty");
        std::fs::write(&p, "").unwrap();
        let e = SerialDrive::open(&p, 115200).err().unwrap().to_string();
        assert!(e.contains("not-a-tty") && e.contains("opening the serial port"), "{e}");
    }
}
