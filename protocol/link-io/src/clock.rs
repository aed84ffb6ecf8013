//! The clock the sans-IO sessions are driven by.

use std::time::{Duration, Instant};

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
