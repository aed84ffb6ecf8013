//! The I/O edge of the link that both ends share: reading the pairing PEM
//! files and the monotonic clock the sans-IO sessions are driven by.
//!
//! `protocol::session::quic` stays sans-IO (it parses PEM bytes); this is the
//! one place that touches the filesystem and `Instant::now()` for it. The
//! station uses it too (`ground-station` already depends on this crate).

use std::path::Path;
use std::time::{Duration, Instant};

use protocol::session::quic::{Identity, QuicConfigError, TlsFiles};

/// Reads and parses one end's PEM files; errors name the file at fault.
pub fn read_pem_files(files: &TlsFiles) -> Result<Identity, QuicConfigError> {
    let read = |path: &Path| {
        std::fs::read(path).map_err(|e| QuicConfigError::File { path: path.display().to_string(), detail: e.to_string() })
    };
    let (cert, key, ca) = (read(&files.cert)?, read(&files.key)?, read(&files.ca_cert)?);
    Identity::from_pem(&cert, &key, &ca).map_err(|e| match e {
        QuicConfigError::Pem { part, detail } => {
            QuicConfigError::File { path: files.path_of(part).display().to_string(), detail }
        }
        other => other,
    })
}

/// A monotonic microsecond clock from an arbitrary origin: the `now_us` the
/// sessions are driven by. Each process has its own; Ping/Pong relates them.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MonotonicClock {
    pub fn new() -> Self {
        // Start at 1 s so that "time zero" never coincides with a real event.
        MonotonicClock { origin: Instant::now() - Duration::from_secs(1) }
    }
    pub fn now_us(&self) -> u64 {
        self.origin.elapsed().as_micros() as u64
    }
    /// The Instant of a clock reading (for timers).
    pub fn instant_at(&self, us: u64) -> Instant {
        self.origin + Duration::from_micros(us)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_and_bad_files_are_named() {
        let f = TlsFiles { ca_cert: "/nonexistent/ca.pem".into(), cert: "/nonexistent/c.pem".into(), key: "/nonexistent/k.pem".into() };
        let e = read_pem_files(&f).err().unwrap().to_string();
        assert!(e.contains("/nonexistent/c.pem"), "{e}");

        // Readable files that are not PEM: the parse error names the file it came from.
        let dir = tempfile::tempdir().unwrap();
        let junk = |name: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, b"not pem").unwrap();
            p
        };
        let f = TlsFiles { ca_cert: junk("ca.pem"), cert: junk("cert.pem"), key: junk("cert.key") };
        let e = read_pem_files(&f).err().unwrap();
        let want = f.cert.display().to_string();
        assert!(matches!(&e, QuicConfigError::File { path, detail } if *path == want && detail.contains("no certificate")), "{e}");
    }

    #[test]
    fn clock_is_monotonic_and_maps_back_to_instants() {
        let c = MonotonicClock::new();
        let a = c.now_us();
        assert!(a >= 1_000_000, "starts at 1 s, got {a}");
        let b = c.now_us();
        assert!(b >= a);
        let at = c.instant_at(b);
        assert!(at <= Instant::now());
        assert_eq!(c.instant_at(a + 1000) - c.instant_at(a), Duration::from_micros(1000));
    }
}
