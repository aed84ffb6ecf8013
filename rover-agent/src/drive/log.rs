//! The log drive: every applied twist as one JSON line, flushed at once, so a
//! test (or an operator with `tail -f`) sees exactly what the motors were told.
//!
//! Line format (one object per line):
//! `{"t_us":…,"unix_us":…,"linear_mps":…,"angular_radps":…,"state":"Driving"|…|null,
//!   "command_sequence":…|null,"frame_sequence":…|null,"reason":"Clear"|…|null,
//!   "valid_until_us":…|null}`
//! `t_us` is the rover's monotonic clock; `unix_us` the wall clock (for
//! comparing with events in other processes); `valid_until_us` (rover clock)
//! is when the twist would stop by itself (watchdog or command expiry).
//!
//! At ~20 lines a second the log grows ~10 kB/s, so a file is rotated when it
//! would pass [`LogLimits::max_bytes`]: `drive.jsonl` becomes `drive.jsonl.1`,
//! `.1` becomes `.2`, … and the oldest beyond [`LogLimits::keep`] is deleted.
//! The disk used is bounded by (keep + 1) × max_bytes. Stdout is not rotated.

use std::io::Write;
use std::path::{Path, PathBuf};

use protocol::messages::{DriveState, SteerReason, Twist};
use serde::{Deserialize, Serialize};

use super::{ApplyInfo, DriveBackend, DriveError};

/// One line of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLine {
    pub t_us: u64,
    pub unix_us: u64,
    pub linear_mps: f32,
    pub angular_radps: f32,
    pub state: Option<DriveState>,
    pub command_sequence: Option<u64>,
    pub frame_sequence: Option<u64>,
    pub reason: Option<SteerReason>,
    /// When this twist stops being valid on its own (rover clock, µs); absent in older logs.
    #[serde(default)]
    pub valid_until_us: Option<u64>,
}

/// How large a drive log may grow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogLimits {
    /// Rotate the file before it passes this many bytes.
    pub max_bytes: u64,
    /// Rotated files kept (`PATH.1` newest … `PATH.keep` oldest).
    pub keep: u32,
}

impl Default for LogLimits {
    fn default() -> Self {
        LogLimits { max_bytes: default_max_bytes(), keep: default_keep() }
    }
}

/// 16 MiB is ~25 minutes of driving; with two rotated files over an hour is kept.
pub fn default_max_bytes() -> u64 {
    16 << 20
}

pub fn default_keep() -> u32 {
    2
}

impl LogLimits {
    pub fn validate(&self) -> Result<(), DriveError> {
        if !(4096..=1 << 40).contains(&self.max_bytes) {
            return Err(err(format!("max_bytes = {} must be in 4096..=2^40", self.max_bytes)));
        }
        if self.keep > 100 {
            return Err(err(format!("keep = {} must be at most 100", self.keep)));
        }
        Ok(())
    }
}

/// Where the lines go.
enum Sink {
    Stdout,
    File { path: PathBuf, file: std::fs::File, bytes: u64, limits: LogLimits },
    Writer(Box<dyn Write + Send>),
}

/// Writes applied commands as JSON lines.
pub struct LogDrive {
    out: Sink,
}

fn err(detail: String) -> DriveError {
    DriveError::Io { backend: "log", detail }
}

fn open_append(path: &Path) -> Result<(std::fs::File, u64), DriveError> {
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| err(format!("{}: {e}", path.display())))?;
    let len = f.metadata().map_err(|e| err(format!("{}: {e}", path.display())))?.len();
    Ok((f, len))
}

/// `PATH.n`, the n-th rotated file of a log.
pub fn rotated_path(path: &Path, n: u32) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(format!(".{n}"));
    PathBuf::from(s)
}

impl LogDrive {
    /// Appends to `path` (created if missing) with the default [`LogLimits`]; `-` is stdout.
    pub fn open(path: &Path) -> Result<Self, DriveError> {
        Self::open_with(path, LogLimits::default())
    }

    /// Appends to `path`, rotating it at `limits`; `-` is stdout.
    pub fn open_with(path: &Path, limits: LogLimits) -> Result<Self, DriveError> {
        limits.validate()?;
        if path == Path::new("-") {
            return Ok(LogDrive { out: Sink::Stdout });
        }
        let (file, bytes) = open_append(path)?;
        Ok(LogDrive { out: Sink::File { path: path.to_path_buf(), file, bytes, limits } })
    }

    /// Writes to any writer (tests, pipes).
    pub fn to_writer(out: Box<dyn Write + Send>) -> Self {
        LogDrive { out: Sink::Writer(out) }
    }

    fn write_line(&mut self, line: &[u8]) -> Result<(), DriveError> {
        let w = |e: std::io::Error| err(e.to_string());
        match &mut self.out {
            Sink::Stdout => {
                let mut o = std::io::stdout().lock();
                o.write_all(line).map_err(w)?;
                o.flush().map_err(w)
            }
            Sink::Writer(o) => {
                o.write_all(line).map_err(w)?;
                o.flush().map_err(w)
            }
            Sink::File { path, file, bytes, limits } => {
                if *bytes > 0 && *bytes + line.len() as u64 > limits.max_bytes {
                    // Oldest first, so no rename overwrites a file still to be shifted.
                    let _ = std::fs::remove_file(rotated_path(path, limits.keep.max(1)));
                    for n in (1..limits.keep).rev() {
                        let _ = std::fs::rename(rotated_path(path, n), rotated_path(path, n + 1));
                    }
                    if limits.keep > 0 {
                        std::fs::rename(&*path, rotated_path(path, 1)).map_err(|e| err(format!("rotating {}: {e}", path.display())))?;
                    } else {
                        std::fs::remove_file(&*path).map_err(|e| err(format!("rotating {}: {e}", path.display())))?;
                    }
                    let (f, _) = open_append(path)?;
                    *file = f;
                    *bytes = 0;
                }
                // One write per line: a line is never split across files or by a crash mid-buffer.
                file.write_all(line).map_err(|e| err(format!("{}: {e}", path.display())))?;
                *bytes += line.len() as u64;
                Ok(())
            }
        }
    }
}

impl DriveBackend for LogDrive {
    fn name(&self) -> &'static str {
        "log"
    }
    fn apply(&mut self, twist: Twist, now_us: u64) -> Result<(), DriveError> {
        self.apply_with(twist, now_us, &ApplyInfo::default())
    }
    fn apply_with(&mut self, twist: Twist, now_us: u64, info: &ApplyInfo) -> Result<(), DriveError> {
        let unix_us = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64);
        let line = LogLine {
            t_us: now_us,
            unix_us,
            linear_mps: twist.linear_mps,
            angular_radps: twist.angular_radps,
            state: info.state,
            command_sequence: info.command_sequence,
            frame_sequence: info.frame_sequence,
            reason: info.reason,
            valid_until_us: info.valid_until_us,
        };
        let mut s = serde_json::to_string(&line).map_err(|e| err(e.to_string()))?;
        s.push('\n');
        self.write_line(s.as_bytes())
    }
}

/// Parses a log file written by [`LogDrive`]; names the line that fails.
pub fn read_log(path: &Path) -> Result<Vec<LogLine>, DriveError> {
    let text = std::fs::read_to_string(path).map_err(|e| err(format!("{}: {e}", path.display())))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| err(format!("{}:{}: {e}", path.display(), i + 1))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_flushed_lines_that_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("drive.jsonl");
        let mut d = LogDrive::open(&p).unwrap();
        d.apply(Twist { linear_mps: 0.5, angular_radps: -0.1 }, 10).unwrap();
        let info = ApplyInfo { state: Some(DriveState::Driving), command_sequence: Some(3), frame_sequence: Some(1), reason: Some(SteerReason::Clear), valid_until_us: None };
        d.apply_with(Twist::STOP, 20, &info).unwrap();
        // No drop/close: the lines must already be on disk.
        let lines = read_log(&p).unwrap();
        assert_eq!(lines.len(), 2);
        assert_eq!((lines[0].t_us, lines[0].linear_mps, lines[0].command_sequence), (10, 0.5, None));
        assert_eq!((lines[1].command_sequence, lines[1].reason), (Some(3), Some(SteerReason::Clear)));
    }

    #[test]
    fn rotates_at_the_limit_and_keeps_a_bounded_number_of_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("drive.jsonl");
        let limits = LogLimits { max_bytes: 4096, keep: 2 };
        let mut d = LogDrive::open_with(&p, limits).unwrap();
        let n = 400u64; // ~150 bytes a line: ~60 kB, many rotations
        for i in 0..n {
            d.apply(Twist { linear_mps: 0.5, angular_radps: 0.0 }, i).unwrap();
        }
        let files = [p.clone(), rotated_path(&p, 1), rotated_path(&p, 2)];
        for f in &files {
            let len = std::fs::metadata(f).unwrap().len();
            assert!(len > 0 && len <= limits.max_bytes, "{} is {len} bytes", f.display());
        }
        assert!(!rotated_path(&p, 3).exists(), "kept more than `keep` rotated files");
        // Every file holds whole lines; the newest line is in PATH, the ones before in .1.
        let cur = read_log(&p).unwrap();
        let prev = read_log(&rotated_path(&p, 1)).unwrap();
        assert_eq!(cur.last().unwrap().t_us, n - 1);
        assert_eq!(prev.last().unwrap().t_us + 1, cur[0].t_us);
        // Reopening appends to the current file, still within the limit.
        drop(d);
        let mut d = LogDrive::open_with(&p, limits).unwrap();
        d.apply(Twist::STOP, n).unwrap();
        assert_eq!(read_log(&p).unwrap().last().unwrap().t_us, n);
        assert!(LogDrive::open_with(&p, LogLimits { max_bytes: 10, keep: 1 }).is_err());
    }

    #[test]
    fn unwritable_path_is_named() {
        let e = LogDrive::open(Path::new("/nonexistent-dir/x.jsonl")).err().unwrap().to_string();
        assert!(e.contains("/nonexistent-dir/x.jsonl"), "{e}");
    }
}
