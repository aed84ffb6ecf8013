//! Telling systemd how the service is doing (`sd_notify`): `READY=1` once
//! the program is up, `STATUS=` lines for `systemctl status`, `STOPPING=1`
//! on the way out, and the watchdog's `WATCHDOG=1` keep-alive.
//!
//! Under a unit with `Type=notify` and `WatchdogSec=`, systemd sets
//! `NOTIFY_SOCKET` and `WATCHDOG_USEC`; without them (a shell, a test) every
//! call here does nothing. The caller pings from the loop whose liveness
//! matters and only while it is healthy, so a wedged loop (or, on the rover,
//! a wedged drive) stops the pings and systemd kills and restarts the
//! service; the rover's unit then stops the motors in `ExecStopPost`.

use std::time::Duration;

/// One program's notifications. Cheap to call often: `watchdog` sends only
/// when a ping is due.
#[derive(Debug)]
pub struct ServiceNotifier {
    /// Whether systemd listens (`NOTIFY_SOCKET` was set).
    enabled: bool,
    /// Half the unit's `WatchdogSec` (systemd's advice), when it has one.
    ping_every_us: Option<u64>,
    next_ping_us: u64,
    last_status: String,
}

impl ServiceNotifier {
    /// Reads `NOTIFY_SOCKET`, `WATCHDOG_USEC` and `WATCHDOG_PID` from the environment.
    pub fn from_env() -> Self {
        let var = |k: &str| std::env::var(k).ok();
        let enabled = var("NOTIFY_SOCKET").is_some();
        Self::new(enabled, watchdog_timeout(var("WATCHDOG_USEC").as_deref(), var("WATCHDOG_PID").as_deref(), std::process::id()))
    }

    /// A notifier with a known watchdog timeout (tests, or `from_env`).
    pub fn new(enabled: bool, watchdog_timeout: Option<Duration>) -> Self {
        // Half the timeout, as sd_watchdog_enabled(3) advises, but at least 1 ms.
        let ping_every_us = watchdog_timeout.map(|t| (t.as_micros() as u64 / 2).max(1_000));
        ServiceNotifier { enabled, ping_every_us, next_ping_us: 0, last_status: String::new() }
    }

    /// The watchdog ping interval, when systemd watches this service.
    pub fn ping_interval(&self) -> Option<Duration> {
        self.ping_every_us.map(Duration::from_micros)
    }

    /// `READY=1` with a status line: start-up is over.
    pub fn ready(&mut self, status: &str) {
        self.last_status = status.to_string();
        self.send(&[sd_notify::NotifyState::Ready, sd_notify::NotifyState::Status(status)]);
    }

    /// `STATUS=…`, sent only when it changed.
    pub fn status(&mut self, status: &str) {
        if self.last_status != status {
            self.last_status = status.to_string();
            self.send(&[sd_notify::NotifyState::Status(status)]);
        }
    }

    /// `STOPPING=1`: the service is shutting down on purpose.
    pub fn stopping(&mut self) {
        self.send(&[sd_notify::NotifyState::Stopping]);
    }

    /// Whether a watchdog ping is due at `now_us` (caller's monotonic clock).
    pub fn ping_due(&self, now_us: u64) -> bool {
        self.enabled && self.ping_every_us.is_some() && now_us >= self.next_ping_us
    }

    /// When the next ping is due (for the caller's timer), if the service is watched.
    pub fn next_ping_us(&self) -> Option<u64> {
        (self.enabled && self.ping_every_us.is_some()).then_some(self.next_ping_us)
    }

    /// Sends `WATCHDOG=1` if one is due; call it only while the service is healthy.
    pub fn watchdog(&mut self, now_us: u64) {
        if let (true, Some(every)) = (self.ping_due(now_us), self.ping_every_us) {
            self.next_ping_us = now_us.saturating_add(every);
            self.send(&[sd_notify::NotifyState::Watchdog]);
        }
    }

    fn send(&self, states: &[sd_notify::NotifyState<'_>]) {
        if !self.enabled {
            return;
        }
        if let Err(e) = sd_notify::notify(false, states) {
            // systemd went away or the socket is wrong: the unit's own timeouts act.
            tracing::warn!(error = %e, "sd_notify failed");
        }
    }
}

/// The watchdog timeout systemd asks `pid` for, as sd_watchdog_enabled(3) reads
/// it: `WATCHDOG_USEC` set and positive, and `WATCHDOG_PID`, when set, this process.
fn watchdog_timeout(usec: Option<&str>, for_pid: Option<&str>, pid: u32) -> Option<Duration> {
    let usec = usec?.parse::<u64>().ok().filter(|&u| u > 0)?;
    match for_pid.map(str::parse::<u32>) {
        None => Some(Duration::from_micros(usec)),
        Some(Ok(p)) if p == pid => Some(Duration::from_micros(usec)),
        Some(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pings_at_half_the_timeout_and_only_when_watched() {
        let mut n = ServiceNotifier::new(true, Some(Duration::from_secs(2)));
        assert_eq!(n.ping_interval(), Some(Duration::from_secs(1)));
        assert!(n.ping_due(0));
        n.watchdog(10);
        assert!(!n.ping_due(500_000));
        assert!(!n.ping_due(1_000_009));
        assert!(n.ping_due(1_000_010));

        // No watchdog, or nobody listening: never due.
        assert!(!ServiceNotifier::new(true, None).ping_due(u64::MAX));
        assert!(!ServiceNotifier::new(false, Some(Duration::from_secs(2))).ping_due(u64::MAX));
        // A tiny timeout still gets a sane interval.
        assert_eq!(ServiceNotifier::new(true, Some(Duration::from_micros(10))).ping_interval(), Some(Duration::from_millis(1)));
    }

    #[test]
    fn the_watchdog_is_ours_only_when_systemd_says_so() {
        assert_eq!(watchdog_timeout(Some("2000000"), None, 7), Some(Duration::from_secs(2)));
        assert_eq!(watchdog_timeout(Some("2000000"), Some("7"), 7), Some(Duration::from_secs(2)));
        // Meant for another process (a parent that forked us), unset, zero or garbage: none.
        assert_eq!(watchdog_timeout(Some("2000000"), Some("8"), 7), None);
        assert_eq!(watchdog_timeout(Some("2000000"), Some("x"), 7), None);
        assert_eq!(watchdog_timeout(None, Some("7"), 7), None);
        assert_eq!(watchdog_timeout(Some("0"), None, 7), None);
        assert_eq!(watchdog_timeout(Some("-5"), None, 7), None);
    }

    #[test]
    fn sends_to_the_notify_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let sock = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        // sd_notify reads the socket from the environment; this test is the crate's only one that sets it.
        std::env::set_var("NOTIFY_SOCKET", &path);
        let mut n = ServiceNotifier::new(true, Some(Duration::from_secs(2)));
        let mut buf = [0u8; 256];
        let mut recv = || {
            let len = sock.recv(&mut buf).unwrap();
            String::from_utf8_lossy(&buf[..len]).into_owned()
        };
        n.ready("up");
        assert_eq!(recv(), "READY=1\nSTATUS=up\n");
        n.status("up"); // unchanged: nothing sent
        n.status("driving");
        assert_eq!(recv(), "STATUS=driving\n");
        n.watchdog(0);
        n.watchdog(1); // not due again yet
        n.stopping();
        assert_eq!(recv(), "WATCHDOG=1\n");
        assert_eq!(recv(), "STOPPING=1\n");
        std::env::remove_var("NOTIFY_SOCKET");
    }
}
