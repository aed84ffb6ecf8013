//! Capped exponential reconnect delays ([`Backoff`]).

/// Capped exponential backoff for reconnects (doubling from `min_us` to `max_us`).
#[derive(Debug, Clone)]
pub struct Backoff {
    min_us: u64,
    max_us: u64,
    next_us: u64,
}

impl Backoff {
    pub fn new(min_us: u64, max_us: u64) -> Self {
        Backoff { min_us, max_us, next_us: min_us }
    }
    /// The delay before the next attempt; each call doubles the following one, up to the cap.
    pub fn next_delay(&mut self) -> u64 {
        let d = self.next_us;
        self.next_us = (self.next_us.saturating_mul(2)).min(self.max_us);
        d
    }
    /// Back to the shortest delay (after a successful connection).
    pub fn reset(&mut self) {
        self.next_us = self.min_us;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_caps_and_resets() {
        let mut b = Backoff::new(100, 2000);
        let d: Vec<u64> = (0..7).map(|_| b.next_delay()).collect();
        assert_eq!(d, vec![100, 200, 400, 800, 1600, 2000, 2000]);
        b.reset();
        assert_eq!(b.next_delay(), 100);
    }
}
