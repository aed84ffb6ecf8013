//! A congestion-controller wrapper that does not treat random radio loss as congestion.
//!
//! Why: Wi-Fi drops a few percent of packets without any queue being full.
//! quinn's controllers react to every loss: cubic and new_reno halve their
//! window (at 5 % loss a rover link falls to ~2 fps), and BBR enters its
//! packet-conservation recovery, which holds a frame's burst back for round
//! trips. [`LossTolerant`] forwards a loss to the controller it wraps only
//! while the recent loss ratio (lost / sent bytes, decayed) is above a
//! tolerance, or on persistent congestion; below it, the wrapped
//! controller's own signals (BBR's bandwidth and RTT model, the pacer) bound
//! the window. Real overload still shows: queue drops push the ratio over the
//! tolerance, and the rover's degradation ladder answers slow sends.

use std::any::Any;
use std::sync::Arc;

use quinn_proto::congestion::{Controller, ControllerFactory, ControllerMetrics};
use std::time::Instant;

use quinn_proto::RttEstimator;

/// Bytes of history the loss ratio is computed over (halved past this).
const HISTORY_BYTES: f64 = 2.0 * 1024.0 * 1024.0;

/// Builds [`LossTolerant`] controllers around `inner`'s.
pub struct LossTolerantConfig {
    pub inner: Arc<dyn ControllerFactory + Send + Sync>,
    /// Loss ratio (0..1) up to which losses are not reported to the inner controller.
    pub tolerance: f64,
}

impl ControllerFactory for LossTolerantConfig {
    fn build(self: Arc<Self>, now: Instant, current_mtu: u16) -> Box<dyn Controller> {
        Box::new(LossTolerant { inner: self.inner.clone().build(now, current_mtu), tolerance: self.tolerance, sent: 0.0, lost: 0.0 })
    }
}

/// See the module docs.
pub struct LossTolerant {
    inner: Box<dyn Controller>,
    tolerance: f64,
    sent: f64,
    lost: f64,
}

impl LossTolerant {
    /// Recent lost / sent bytes.
    pub fn loss_ratio(&self) -> f64 {
        if self.sent > 0.0 {
            (self.lost / self.sent).min(1.0)
        } else {
            1.0
        }
    }

    fn decay(&mut self) {
        if self.sent > HISTORY_BYTES {
            self.sent *= 0.5;
            self.lost *= 0.5;
        }
    }
}

impl Controller for LossTolerant {
    fn on_sent(&mut self, now: Instant, bytes: u64, last_packet_number: u64) {
        self.sent += bytes as f64;
        self.decay();
        self.inner.on_sent(now, bytes, last_packet_number);
    }

    fn on_ack(&mut self, now: Instant, sent: Instant, bytes: u64, app_limited: bool, rtt: &RttEstimator) {
        self.inner.on_ack(now, sent, bytes, app_limited, rtt);
    }

    fn on_end_acks(&mut self, now: Instant, in_flight: u64, app_limited: bool, largest_packet_num_acked: Option<u64>) {
        self.inner.on_end_acks(now, in_flight, app_limited, largest_packet_num_acked);
    }

    fn on_congestion_event(&mut self, now: Instant, sent: Instant, is_persistent_congestion: bool, lost_bytes: u64) {
        self.lost += lost_bytes as f64;
        // An ECN mark (0 bytes lost) is a queue saying so: always pass it on.
        if is_persistent_congestion || lost_bytes == 0 || self.loss_ratio() > self.tolerance {
            self.inner.on_congestion_event(now, sent, is_persistent_congestion, lost_bytes);
        }
    }

    fn on_mtu_update(&mut self, new_mtu: u16) {
        self.inner.on_mtu_update(new_mtu);
    }

    fn window(&self) -> u64 {
        self.inner.window()
    }

    fn metrics(&self) -> ControllerMetrics {
        self.inner.metrics()
    }

    fn clone_box(&self) -> Box<dyn Controller> {
        Box::new(LossTolerant { inner: self.inner.clone_box(), tolerance: self.tolerance, sent: self.sent, lost: self.lost })
    }

    fn initial_window(&self) -> u64 {
        self.inner.initial_window()
    }

    fn into_any(self: Box<Self>) -> Box<dyn Any> {
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quinn_proto::congestion::NewRenoConfig;

    /// NewReno halves its window on every reported loss: a visible probe of
    /// what the wrapper lets through.
    fn wrapped(tolerance: f64) -> (Box<dyn Controller>, Instant) {
        let now = Instant::now();
        let cfg = Arc::new(LossTolerantConfig { inner: Arc::new(NewRenoConfig::default()), tolerance });
        (cfg.build(now, 1200), now)
    }

    /// Sends `packets` of 1200 bytes, losing every `every`-th; returns the window after.
    fn run(c: &mut dyn Controller, start: Instant, packets: u64, every: u64) -> u64 {
        for i in 0..packets {
            let t = start + std::time::Duration::from_millis(i);
            c.on_sent(t, 1200, i);
            if i % every == every - 1 {
                c.on_congestion_event(t, t, false, 1200);
            }
        }
        c.window()
    }

    #[test]
    fn random_loss_below_the_tolerance_is_not_congestion() {
        let (mut c, now) = wrapped(0.15);
        let w0 = c.window();
        // 5 % loss: the window is untouched.
        assert_eq!(run(&mut *c, now, 2000, 20), w0);
        // The same loss without the wrapper's tolerance halves it.
        let (mut plain, now) = wrapped(0.0);
        assert!(run(&mut *plain, now, 2000, 20) < w0);
    }

    #[test]
    fn heavy_loss_and_persistent_congestion_get_through() {
        let (mut c, now) = wrapped(0.15);
        let w0 = c.window();
        // 1 in 3 lost (33 %): overload, passed on.
        assert!(run(&mut *c, now, 600, 3) < w0);
        let (mut c, now) = wrapped(0.15);
        let later = now + std::time::Duration::from_millis(5);
        for i in 0..100 {
            c.on_sent(later, 1200, i);
        }
        c.on_congestion_event(later, later, true, 1200);
        assert!(c.window() < w0, "persistent congestion ignored");
    }

    #[test]
    fn loss_ratio_forgets_old_history() {
        let (mut c, now) = wrapped(0.15);
        // A burst early on, then a long clean stretch.
        run(&mut *c, now, 100, 2);
        let lt = c.into_any().downcast::<LossTolerant>().expect("a LossTolerant");
        assert!(lt.loss_ratio() > 0.4);
        let mut c: Box<dyn Controller> = lt;
        run(&mut *c, now, 10_000, u64::MAX);
        let lt = c.into_any().downcast::<LossTolerant>().unwrap();
        assert!(lt.loss_ratio() < 0.01, "{}", lt.loss_ratio());
    }
}
