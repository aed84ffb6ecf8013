//! The serial drive: a one-line-per-command text protocol for a motor
//! controller (an Arduino, a Roboclaw bridge, …):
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
//! `drive_interval_ms` (50 ms) while driving. The port is opened as a plain
//! file, so a pty or a regular file works for tests; when it is a terminal
//! its speed is set with `stty`.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};

use protocol::messages::Twist;

use super::{ApplyInfo, DriveBackend, DriveError};

/// Baud rates `stty` accepts that controllers commonly use.
pub const BAUDS: [u32; 8] = [9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600];

pub fn default_baud() -> u32 {
    115200
}

/// Writes `V` lines to a serial port or file.
pub struct SerialDrive {
    port: PathBuf,
    out: std::fs::File,
}

fn err(port: &Path, detail: impl std::fmt::Display) -> DriveError {
    DriveError::Io { backend: "serial", detail: format!("{}: {detail}", port.display()) }
}

impl SerialDrive {
    pub fn open(port: &Path, baud: u32) -> Result<Self, DriveError> {
        if !BAUDS.contains(&baud) {
            return Err(err(port, format!("unsupported baud {baud}")));
        }
        let out = std::fs::OpenOptions::new().write(true).create(false).open(port).map_err(|e| err(port, e))?;
        if out.is_terminal() {
            // Raw mode: no newline translation or echo on the controller's line.
            let status = std::process::Command::new("stty")
                .arg("-F")
                .arg(port)
                .args([baud.to_string().as_str(), "raw", "-echo"])
                .status()
                .map_err(|e| err(port, format!("running stty: {e}")))?;
            if !status.success() {
                return Err(err(port, format!("stty failed ({status})")));
            }
        }
        Ok(SerialDrive { port: port.to_path_buf(), out })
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
        self.out.write_all(line(twist, ttl_ms(info, now_us)).as_bytes()).map_err(|e| err(&self.port, e))?;
        self.out.flush().map_err(|e| err(&self.port, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_protocol_lines_to_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("tty");
        std::fs::write(&p, "").unwrap();
        let mut d = SerialDrive::open(&p, 115200).unwrap();
        let info = ApplyInfo { valid_until_us: Some(1_250_999), ..Default::default() };
        d.apply_with(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 1_000_000, &info).unwrap();
        // Late in its life the ttl shrinks; past it, 0.
        d.apply_with(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 1_200_000, &info).unwrap();
        d.apply_with(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 1_300_000, &info).unwrap();
        // A stop is 0 whatever it is told; a twist with no validity too.
        d.apply_with(Twist::STOP, 1_000_000, &info).unwrap();
        d.apply(Twist { linear_mps: 0.1, angular_radps: 0.0 }, 1).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "V 0.500 -0.250 250\nV 0.500 -0.250 50\nV 0.500 -0.250 0\nV 0.000 0.000 0\nV 0.100 0.000 0\n"
        );
    }

    #[test]
    fn missing_port_and_bad_baud_are_errors() {
        assert!(SerialDrive::open(Path::new("/dev/does-not-exist"), 115200).is_err());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("tty");
        std::fs::write(&p, "").unwrap();
        assert!(SerialDrive::open(&p, 12345).is_err());
    }
}
