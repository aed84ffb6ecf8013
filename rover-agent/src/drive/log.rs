//! The log drive: every applied twist as one JSON line, flushed at once, so a
//! test (or an operator with `tail -f`) sees exactly what the motors were told.
//!
//! Line format (one object per line):
//! `{"t_us":…,"unix_us":…,"linear_mps":…,"angular_radps":…,"state":"Driving"|…|null,
//!   "command_sequence":…|null,"frame_sequence":…|null,"reason":"Clear"|…|null}`
//! `t_us` is the rover's monotonic clock; `unix_us` the wall clock (for
//! comparing with events in other processes).

use std::io::Write;
use std::path::Path;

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
}

/// Writes applied commands as JSON lines.
pub struct LogDrive {
    out: Box<dyn Write + Send>,
}

fn err(detail: String) -> DriveError {
    DriveError::Io { backend: "log", detail }
}

impl LogDrive {
    /// Appends to `path` (created if missing); `-` is stdout.
    pub fn open(path: &Path) -> Result<Self, DriveError> {
        if path == Path::new("-") {
            return Ok(LogDrive { out: Box::new(std::io::stdout()) });
        }
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| err(format!("{}: {e}", path.display())))?;
        Ok(LogDrive { out: Box::new(f) })
    }

    /// Writes to any writer (tests, pipes).
    pub fn to_writer(out: Box<dyn Write + Send>) -> Self {
        LogDrive { out }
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
        };
        let mut s = serde_json::to_string(&line).map_err(|e| err(e.to_string()))?;
        s.push('\n');
        self.out.write_all(s.as_bytes()).map_err(|e| err(e.to_string()))?;
        self.out.flush().map_err(|e| err(e.to_string()))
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
        let info = ApplyInfo { state: Some(DriveState::Driving), command_sequence: Some(3), frame_sequence: Some(1), reason: Some(SteerReason::Clear) };
        d.apply_with(Twist::STOP, 20, &info).unwrap();
        // No drop/close: the lines must already be on disk.
        let lines = read_log(&p).unwrap();
        assert_eq!(lines.len(), 2);
        assert_eq!((lines[0].t_us, lines[0].linear_mps, lines[0].command_sequence), (10, 0.5, None));
        assert_eq!((lines[1].command_sequence, lines[1].reason), (Some(3), Some(SteerReason::Clear)));
    }

    #[test]
    fn unwritable_path_is_named() {
        let e = LogDrive::open(Path::new("/nonexistent-dir/x.jsonl")).err().unwrap().to_string();
        assert!(e.contains("/nonexistent-dir/x.jsonl"), "{e}");
    }
}
