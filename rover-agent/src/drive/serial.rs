//! The serial drive: a one-line-per-command text protocol for a motor
//! controller (an Arduino, a Roboclaw bridge, …):
//!
//! ```text
//! V <linear_mps> <angular_radps>\n
//! ```
//!
//! both as decimal numbers with 3 decimals (`V 0.500 -0.250`); a stop is
//! `V 0.000 0.000`. The controller should itself stop if no line arrives for
//! a few hundred ms (defence in depth: the agent sends at ≥ 20 Hz while
//! driving). The port is opened as a plain file, so a pty or a regular file
//! works for tests; when it is a terminal its speed is set with `stty`.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};

use protocol::messages::Twist;

use super::{DriveBackend, DriveError};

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

/// The protocol line for a twist.
pub fn line(twist: Twist) -> String {
    format!("V {:.3} {:.3}\n", twist.linear_mps, twist.angular_radps)
}

impl DriveBackend for SerialDrive {
    fn name(&self) -> &'static str {
        "serial"
    }
    fn apply(&mut self, twist: Twist, _now_us: u64) -> Result<(), DriveError> {
        self.out.write_all(line(twist).as_bytes()).map_err(|e| err(&self.port, e))?;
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
        d.apply(Twist { linear_mps: 0.5, angular_radps: -0.25 }, 0).unwrap();
        d.apply(Twist::STOP, 1).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "V 0.500 -0.250\nV 0.000 0.000\n");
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
