//! Rate limits for log lines.

/// Rate limit for warnings a peer can trigger at will (refused connections,
/// rejected commands): the first one in each interval is logged, with how many
/// were suppressed since the last one logged. Pure logic on a caller's clock.
#[derive(Debug, Clone)]
pub struct LogLimiter {
    interval_us: u64,
    next_us: u64,
    suppressed: u64,
}

impl LogLimiter {
    pub fn new(interval_us: u64) -> Self {
        LogLimiter { interval_us, next_us: 0, suppressed: 0 }
    }
    /// `Some(suppressed)` when this event should be logged now, else `None` (counted).
    pub fn allow(&mut self, now_us: u64) -> Option<u64> {
        if now_us >= self.next_us {
            self.next_us = now_us.saturating_add(self.interval_us);
            Some(std::mem::take(&mut self.suppressed))
        } else {
            self.suppressed += 1;
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_limiter_logs_one_per_interval_and_counts_the_rest() {
        let mut l = LogLimiter::new(1_000);
        assert_eq!(l.allow(5_000), Some(0));
        assert_eq!(l.allow(5_500), None);
        assert_eq!(l.allow(5_999), None);
        assert_eq!(l.allow(6_000), Some(2));
        assert_eq!(l.allow(9_000), Some(0));
    }
}
