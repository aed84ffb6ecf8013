//! Ping/Pong clock-offset estimation, used by both ends ([`ClockSync`], [`answer_ping`]).

use std::collections::VecDeque;

use super::SessionError;
use crate::messages::{Ping, Pong};

/// How many recent Ping/Pong samples the offset estimate is chosen from.
const CLOCK_WINDOW: usize = 16;
/// Until this many samples are in, pings go 8× as often (at least 10 ms apart): the
/// first seconds of a connection need a good offset as much as the rest.
const CLOCK_WARMUP_SAMPLES: usize = 8;
/// Pongs with a longer round trip than this are ignored (queued behind a frame, useless).
const CLOCK_MAX_RTT_US: u64 = 2_000_000;

/// Estimates `peer_clock − local_clock` from Ping/Pong exchanges (NTP-style,
/// taking the minimum-RTT sample of a sliding window, which is the one least
/// disturbed by queueing).
#[derive(Debug, Clone)]
pub struct ClockSync {
    interval_us: u64,
    next_ping_us: u64,
    nonce: u64,
    outstanding: VecDeque<Ping>,
    samples: VecDeque<(u64, i64)>,
}

impl ClockSync {
    /// Pings every `interval_us` (8× as often until [`CLOCK_WARMUP_SAMPLES`]
    /// pongs are in), the first one at once.
    pub fn new(interval_us: u64, now_us: u64) -> Self {
        ClockSync { interval_us, next_ping_us: now_us, nonce: 0, outstanding: VecDeque::new(), samples: VecDeque::new() }
    }

    /// A ping to send now, if one is due.
    pub fn poll_ping(&mut self, now_us: u64) -> Option<Ping> {
        if now_us < self.next_ping_us {
            return None;
        }
        let interval = if self.samples.len() < CLOCK_WARMUP_SAMPLES { (self.interval_us / 8).max(10_000).min(self.interval_us) } else { self.interval_us };
        self.next_ping_us = now_us + interval;
        self.nonce += 1;
        let ping = Ping { nonce: self.nonce, sent_us: now_us };
        self.outstanding.push_back(ping);
        if self.outstanding.len() > CLOCK_WINDOW {
            self.outstanding.pop_front();
        }
        Some(ping)
    }

    /// When the next ping is due.
    pub fn next_ping_us(&self) -> u64 {
        self.next_ping_us
    }

    /// Takes in a pong; errors (and ignores it) if it answers no ping of ours.
    pub fn on_pong(&mut self, pong: Pong, now_us: u64) -> Result<(), SessionError> {
        let idx = self
            .outstanding
            .iter()
            .position(|p| p.nonce == pong.nonce && p.sent_us == pong.ping_sent_us)
            .ok_or(SessionError::BadPong("unknown nonce"))?;
        self.outstanding.remove(idx);
        if pong.ping_sent_us > now_us {
            return Err(SessionError::BadPong("sent in the future"));
        }
        let rtt = now_us - pong.ping_sent_us;
        if rtt > CLOCK_MAX_RTT_US {
            return Err(SessionError::BadPong("round trip too long to be useful"));
        }
        // i128: a hostile peer's reply_us may be anything; clamp rather than overflow.
        let offset = (pong.reply_us as i128 - (pong.ping_sent_us + rtt / 2) as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64;
        self.samples.push_back((rtt, offset));
        if self.samples.len() > CLOCK_WINDOW {
            self.samples.pop_front();
        }
        Ok(())
    }

    /// `peer_clock − local_clock` (µs), once a pong has arrived.
    pub fn offset_us(&self) -> Option<i64> {
        self.samples.iter().min_by_key(|s| s.0).map(|s| s.1)
    }

    /// Round trip of the best sample (µs).
    pub fn rtt_us(&self) -> Option<u64> {
        self.samples.iter().map(|s| s.0).min()
    }

    /// A local time expressed on the peer's clock.
    pub fn to_peer(&self, local_us: u64) -> Option<u64> {
        self.offset_us().map(|o| (local_us as i64).saturating_add(o).max(0) as u64)
    }

    /// A peer time expressed on the local clock.
    pub fn to_local(&self, peer_us: u64) -> Option<u64> {
        self.offset_us().map(|o| (peer_us as i64).saturating_sub(o).max(0) as u64)
    }

    /// Forgets everything (new connection: the peer may have restarted with a new clock).
    pub fn reset(&mut self, now_us: u64) {
        *self = ClockSync::new(self.interval_us, now_us);
    }
}

/// The answer to a peer's ping.
pub fn answer_ping(ping: Ping, now_us: u64) -> Pong {
    Pong { nonce: ping.nonce, ping_sent_us: ping.sent_us, reply_us: now_us }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::tests::MS;

    #[test]
    fn clock_offset_from_symmetric_exchange() {
        // Peer clock = local + 5 s; one-way delay 10 ms each way.
        let mut c = ClockSync::new(100 * MS, 0);
        let p = c.poll_ping(0).unwrap();
        assert!(c.poll_ping(10 * MS).is_none(), "second ping before the warm-up interval");
        let pong = answer_ping(p, 5_000_000 + 10 * MS);
        c.on_pong(pong, 20 * MS).unwrap();
        assert_eq!(c.offset_us(), Some(5_000_000));
        assert_eq!(c.to_peer(1_000), Some(5_001_000));
        assert_eq!(c.to_local(5_001_000), Some(1_000));
    }

    #[test]
    fn pings_come_fast_until_the_window_has_samples() {
        let mut c = ClockSync::new(200 * MS, 0);
        let mut now = 0;
        let mut times = vec![];
        while times.len() < CLOCK_WARMUP_SAMPLES + 3 {
            if let Some(p) = c.poll_ping(now) {
                times.push(now);
                c.on_pong(answer_ping(p, now + MS), now + 2 * MS).unwrap();
            }
            now += MS;
        }
        let gaps: Vec<u64> = times.windows(2).map(|w| (w[1] - w[0]) / MS).collect();
        // 25 ms apart while warming up, then the configured 200 ms.
        assert!(gaps[..CLOCK_WARMUP_SAMPLES - 1].iter().all(|&g| g == 25), "{gaps:?}");
        assert!(gaps[CLOCK_WARMUP_SAMPLES..].iter().all(|&g| g == 200), "{gaps:?}");
    }

    #[test]
    fn hostile_pong_times_do_not_overflow() {
        // A peer may put any reply time in a Pong that echoes our ping.
        for reply_us in [u64::MAX, 1 << 63, 0] {
            let mut c = ClockSync::new(100 * MS, 0);
            let p = c.poll_ping(10 * MS).unwrap();
            c.on_pong(answer_ping(p, reply_us), 20 * MS).unwrap();
            let o = c.offset_us().unwrap();
            assert!(c.to_local(reply_us).is_some() && c.to_peer(0).is_some(), "offset {o}");
        }
    }

    #[test]
    fn clock_prefers_min_rtt_and_rejects_foreign_pongs() {
        let mut c = ClockSync::new(100 * MS, 0);
        // Sample 1: asymmetric queueing (60 ms out, 0 back) gives a wrong offset with big RTT.
        let p1 = c.poll_ping(0).unwrap();
        c.on_pong(answer_ping(p1, 1_000_000 + 60 * MS), 60 * MS).unwrap();
        // Sample 2: symmetric 2 ms each way.
        let p2 = c.poll_ping(100 * MS).unwrap();
        c.on_pong(answer_ping(p2, 1_000_000 + 102 * MS), 104 * MS).unwrap();
        assert_eq!(c.offset_us(), Some(1_000_000));
        // A pong for a nonce we never sent, and a replay, are errors and change nothing.
        let bogus = Pong { nonce: 999, ping_sent_us: 0, reply_us: 0 };
        assert!(c.on_pong(bogus, 200 * MS).is_err());
        assert!(c.on_pong(answer_ping(p2, 0), 200 * MS).is_err(), "replayed pong accepted");
        assert_eq!(c.offset_us(), Some(1_000_000));
        // A pong after an absurd round trip is ignored.
        let p3 = c.poll_ping(300 * MS).unwrap();
        assert!(c.on_pong(answer_ping(p3, 0), 300 * MS + CLOCK_MAX_RTT_US + 1).is_err());
    }
}
