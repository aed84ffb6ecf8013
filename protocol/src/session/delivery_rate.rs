//! A congestion controller for the rover's frame flow ([`DeliveryRate`]):
//! BBR's model of the path, without BBR's ProbeRTT.
//!
//! The window is `2 × delivery rate × min RTT` (BBR's cwnd: twice the
//! path's bandwidth-delay product), measured the way BBR measures it
//! (delivered bytes over the send or ack interval, whichever is longer, a
//! windowed max; RTT a windowed min), and never below a floor that starts at
//! the initial window and only congestion lowers.
//!
//! Why not quinn's BBR (0.11): it enters ProbeRTT on the first round of acks
//! that is not app-limited, because its min-RTT timestamp starts unset and so
//! counts as expired. That is the first frame burst of every connection: the
//! window falls to 4 packets for 200 ms and more, the first frame takes
//! 135–250 ms to leave and the first frames processed get their commands
//! 65–110 ms after capture (measured through the lossy relay); and again
//! every 10 s. A flow like ours, a frame every 33 ms, drains the
//! queue between frames, so its RTT samples find the path's floor without
//! ever emptying the pipe on purpose.
//!
//! Loss: wrap it in [`super::loss_tolerant::LossTolerant`], which only passes
//! on loss above the radio's own. A loss passed on (one event per RTT) drops
//! the floor to the model's window less 30 %, so the model paces from then on,
//! and lowers the rate estimate by 15 % (a queue overflowing says the path
//! carries less than measured). After a second without such loss the floor
//! grows back, by a quarter of the initial window a second. Persistent
//! congestion (RFC 9002 §7.6) drops to the minimum window and forgets the rate.

use std::any::Any;
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use quinn_proto::congestion::{Controller, ControllerFactory};
use quinn_proto::RttEstimator;

/// BBR's steady-state cwnd gain: room for the acks' delay behind the data.
const CWND_GAIN: f64 = 2.0;
/// The delivery rate is the max over this long (8 buckets).
const RATE_WINDOW: Duration = Duration::from_secs(2);
/// The min RTT is the min over this long (8 buckets), as BBR's 10 s filter.
const MIN_RTT_WINDOW: Duration = Duration::from_secs(10);
/// A passed-on loss sets the floor to the smaller of itself and the model's
/// window, times this…
const FLOOR_BACKOFF: f64 = 0.7;
/// …and multiplies the rate estimate by this.
const RATE_BACKOFF: f64 = 0.85;
/// The floor regrows only after this long without a passed-on loss…
const FLOOR_QUIET: Duration = Duration::from_secs(1);
/// …by this share of the initial window a second.
const FLOOR_REGROWTH: f64 = 0.25;
/// Send records kept for rate samples (one per `on_sent`, i.e. per packet or GSO batch).
const MAX_SENT_RECORDS: usize = 16_384;
/// A window beyond this is no limit at all for a rover link.
const MAX_WINDOW: u64 = 64 * 1024 * 1024;

/// Builds [`DeliveryRate`] controllers.
#[derive(Debug, Clone)]
pub struct DeliveryRateConfig {
    /// The window before anything is measured, and the floor's ceiling (bytes).
    pub initial_window: u64,
}

impl Default for DeliveryRateConfig {
    /// 4 MiB. quinn paces 1.25 windows per smoothed RTT, so the window also
    /// sets how fast a frame's burst leaves: at quinn BBR's 240 kB and a 45 ms
    /// RTT a 130 kB frame (848×480 with its recovery shards) takes 20 ms to
    /// go out, at 4 MiB about 1 ms. A path that cannot take such bursts loses
    /// more than the radio does, and the floor gives way to the model.
    fn default() -> Self {
        DeliveryRateConfig { initial_window: 4 * 1024 * 1024 }
    }
}

impl ControllerFactory for DeliveryRateConfig {
    fn build(self: Arc<Self>, now: Instant, current_mtu: u16) -> Box<dyn Controller> {
        Box::new(DeliveryRate::new(self.initial_window, now, current_mtu))
    }
}

/// What the delivery state was when a packet (or a GSO batch) was sent: its
/// rate sample is taken against this when it is acked (BBR's per-packet state).
#[derive(Debug, Clone, Copy)]
struct SentRecord {
    time: Instant,
    delivered: u64,
    delivered_time: Instant,
    first_sent_time: Instant,
}

/// A max (or min) over a sliding time window, kept in 8 buckets; once every
/// bucket has aged out it holds its newest bucket's value, so an app-limited
/// flow that stops feeding it samples keeps an estimate (as BBR's filter does).
#[derive(Debug, Clone)]
struct WindowedExtreme {
    epoch: Instant,
    bucket: Duration,
    max: bool,
    slots: [Option<(u64, f64)>; 8],
    last: Option<f64>,
}

impl WindowedExtreme {
    fn new(epoch: Instant, window: Duration, max: bool) -> Self {
        WindowedExtreme { epoch, bucket: window / 8, max, slots: [None; 8], last: None }
    }

    fn index(&self, now: Instant) -> u64 {
        (now.saturating_duration_since(self.epoch).as_nanos() / self.bucket.as_nanos().max(1)) as u64
    }

    fn better(&self, a: f64, b: f64) -> f64 {
        if self.max {
            a.max(b)
        } else {
            a.min(b)
        }
    }

    fn update(&mut self, now: Instant, v: f64) {
        let i = self.index(now);
        let k = (i % 8) as usize;
        let v = match self.slots[k] {
            Some((j, old)) if j == i => self.better(old, v),
            _ => v,
        };
        self.slots[k] = Some((i, v));
        self.last = Some(v);
    }

    /// The extreme of the buckets still inside the window.
    fn live(&self, now: Instant) -> Option<f64> {
        let i = self.index(now);
        self.slots
            .iter()
            .flatten()
            .filter(|(j, _)| i.saturating_sub(*j) < 8)
            .map(|&(_, v)| v)
            .reduce(|a, b| self.better(a, b))
    }

    fn get(&self, now: Instant) -> Option<f64> {
        self.live(now).or(self.last)
    }

    fn scale(&mut self, k: f64) {
        for (_, v) in self.slots.iter_mut().flatten() {
            *v *= k;
        }
        if let Some(v) = self.last.as_mut() {
            *v *= k;
        }
    }

    fn reset(&mut self) {
        self.slots = [None; 8];
        self.last = None;
    }
}

/// See the module docs.
#[derive(Debug, Clone)]
pub struct DeliveryRate {
    initial_window: u64,
    mtu: u64,
    /// Bytes acked so far, and when the last of them was.
    delivered: u64,
    delivered_time: Instant,
    /// Send time of the packet most recently acked (BBR's `first_sent_time`).
    first_sent_time: Instant,
    /// Bytes in flight as quinn last reported them, kept up by what was sent, acked or lost since.
    in_flight: u64,
    sent: VecDeque<SentRecord>,
    /// Delivery rate (bytes/s), windowed max.
    rate: WindowedExtreme,
    /// RTT (s), windowed min of `ack time − send time`.
    min_rtt: WindowedExtreme,
    /// The cached estimates `window()` reads (it has no clock).
    rate_now: f64,
    min_rtt_now: Option<f64>,
    /// The window's floor (bytes).
    floor: f64,
    smoothed_rtt: Duration,
    last_backoff: Option<Instant>,
    last_end_acks: Instant,
}

impl DeliveryRate {
    pub fn new(initial_window: u64, now: Instant, current_mtu: u16) -> Self {
        DeliveryRate {
            initial_window,
            mtu: current_mtu as u64,
            delivered: 0,
            delivered_time: now,
            first_sent_time: now,
            in_flight: 0,
            sent: VecDeque::new(),
            rate: WindowedExtreme::new(now, RATE_WINDOW, true),
            min_rtt: WindowedExtreme::new(now, MIN_RTT_WINDOW, false),
            rate_now: 0.0,
            min_rtt_now: None,
            floor: initial_window as f64,
            smoothed_rtt: Duration::from_millis(100),
            last_backoff: None,
            last_end_acks: now,
        }
    }

    fn min_window(&self) -> u64 {
        4 * self.mtu
    }

    /// The delivery-rate estimate (bytes/s; 0 before the first sample).
    pub fn rate_bytes_per_s(&self) -> f64 {
        self.rate_now
    }

    /// The min-RTT estimate (None before the first ack).
    pub fn min_rtt(&self) -> Option<Duration> {
        self.min_rtt_now.map(Duration::from_secs_f64)
    }

    /// The model's window: `CWND_GAIN` × rate × min RTT (bytes; 0 before
    /// anything is measured).
    fn model_window(&self) -> f64 {
        CWND_GAIN * self.rate_now * self.min_rtt_now.unwrap_or(0.0)
    }

    /// `on_ack` with quinn's smoothed RTT (an `RttEstimator` cannot be built outside quinn).
    fn acked(&mut self, now: Instant, sent: Instant, bytes: u64, app_limited: bool, smoothed_rtt: Duration) {
        self.delivered += bytes;
        self.delivered_time = now;
        self.in_flight = self.in_flight.saturating_sub(bytes);
        self.smoothed_rtt = smoothed_rtt;
        self.min_rtt.update(now, now.saturating_duration_since(sent).as_secs_f64());
        self.min_rtt_now = self.min_rtt.get(now);
        self.rate_sample(now, sent, app_limited);
    }

    /// Takes BBR's rate sample for the packet sent at `sent`, acked now.
    fn rate_sample(&mut self, now: Instant, sent: Instant, app_limited: bool) {
        // Records far older than this ack's packet belong to packets acked or lost long ago.
        let stale = sent.checked_sub(Duration::from_secs(1)).unwrap_or(sent);
        while self.sent.front().is_some_and(|r| r.time < stale) {
            self.sent.pop_front();
        }
        let at = self.sent.partition_point(|r| r.time < sent);
        let Some(r) = self.sent.get(at).copied().filter(|r| r.time == sent) else { return };
        self.first_sent_time = r.time;
        let send_elapsed = r.time.saturating_duration_since(r.first_sent_time);
        let ack_elapsed = now.saturating_duration_since(r.delivered_time);
        let interval = send_elapsed.max(ack_elapsed).as_secs_f64();
        // BBR discards samples over less than a min RTT; here that cannot
        // happen (the interval is at least this packet's RTT, which is at
        // least the min RTT), but one over under 100 µs (loopback) is noise
        // and nearly a division by zero.
        if interval < 1e-4 {
            return;
        }
        let rate = (self.delivered - r.delivered) as f64 / interval;
        // An app-limited sample says the path carries at least this much: it
        // may only raise the estimate.
        if !app_limited || rate > self.rate.get(now).unwrap_or(0.0) {
            self.rate.update(now, rate);
        }
    }
}

impl Controller for DeliveryRate {
    fn on_sent(&mut self, now: Instant, bytes: u64, _last_packet_number: u64) {
        if self.in_flight == 0 {
            // Nothing in flight: the next rate sample starts here (BBR's restart from idle).
            self.first_sent_time = now;
            self.delivered_time = now;
        }
        if self.sent.len() == MAX_SENT_RECORDS {
            self.sent.pop_front();
        }
        self.sent.push_back(SentRecord { time: now, delivered: self.delivered, delivered_time: self.delivered_time, first_sent_time: self.first_sent_time });
        self.in_flight += bytes;
    }

    fn on_ack(&mut self, now: Instant, sent: Instant, bytes: u64, app_limited: bool, rtt: &RttEstimator) {
        self.acked(now, sent, bytes, app_limited, rtt.get());
    }

    fn on_end_acks(&mut self, now: Instant, in_flight: u64, _app_limited: bool, _largest_packet_num_acked: Option<u64>) {
        self.in_flight = in_flight;
        self.rate_now = self.rate.get(now).unwrap_or(0.0);
        self.min_rtt_now = self.min_rtt.get(now);
        // The floor grows back once no loss has been passed on for FLOOR_QUIET,
        // by FLOOR_REGROWTH of the initial window a second.
        let dt = now.saturating_duration_since(self.last_end_acks).min(Duration::from_millis(100));
        self.last_end_acks = now;
        if self.last_backoff.is_none_or(|t| now.saturating_duration_since(t) > FLOOR_QUIET) {
            self.floor = (self.floor + FLOOR_REGROWTH * self.initial_window as f64 * dt.as_secs_f64()).min(self.initial_window as f64);
        }
    }

    fn on_congestion_event(&mut self, now: Instant, _sent: Instant, is_persistent_congestion: bool, lost_bytes: u64) {
        self.in_flight = self.in_flight.saturating_sub(lost_bytes);
        if is_persistent_congestion {
            self.floor = self.min_window() as f64;
            self.rate.reset();
            self.rate_now = 0.0;
            self.last_backoff = Some(now);
            return;
        }
        // One back-off per round trip: a burst of losses is one event.
        if self.last_backoff.is_some_and(|t| now.saturating_duration_since(t) < self.smoothed_rtt) {
            return;
        }
        self.last_backoff = Some(now);
        // Congestion says the measured model is the better guide: the floor
        // falls to the smaller of itself and the model's window, less 30 %.
        let model = self.model_window();
        let floor = if model > 0.0 { self.floor.min(model) } else { self.floor };
        self.floor = (floor * FLOOR_BACKOFF).max(self.min_window() as f64);
        // A queue overflowing says the path carries less than measured.
        self.rate.scale(RATE_BACKOFF);
        self.rate_now *= RATE_BACKOFF;
    }

    fn on_mtu_update(&mut self, new_mtu: u16) {
        self.mtu = new_mtu as u64;
    }

    fn window(&self) -> u64 {
        (self.model_window().max(self.floor) as u64).clamp(self.min_window(), MAX_WINDOW)
    }

    fn clone_box(&self) -> Box<dyn Controller> {
        Box::new(self.clone())
    }

    fn initial_window(&self) -> u64 {
        self.initial_window
    }

    fn into_any(self: Box<Self>) -> Box<dyn Any> {
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PACKET: u64 = 1200;
    const MTU: u16 = 1200;

    /// Runs `c` over a simulated path for `secs`: a bottleneck of `rate`
    /// bytes/s (None: unlimited), then a fixed round trip. The application
    /// queues `frame.1` bytes every `frame.0` (None: it always has data);
    /// packets leave whenever the window allows, and each is acked a round
    /// trip after it clears the bottleneck. Returns the smallest window seen
    /// once the first ack is in.
    fn simulate(c: &mut DeliveryRate, start: Instant, secs: f64, rate: Option<f64>, rtt: Duration, frame: Option<(Duration, u64)>) -> u64 {
        let step = Duration::from_micros(100);
        let mut acks: VecDeque<(Instant, Instant)> = VecDeque::new();
        let (mut backlog, mut in_flight, mut pn) = (0u64, 0u64, 0u64);
        let (mut next_frame, mut free_at) = (start, start);
        let mut smallest = u64::MAX;
        let mut acked_any = false;
        for k in 0..(secs / step.as_secs_f64()) as u32 {
            let t = start + step * k;
            match frame {
                Some((every, bytes)) if t >= next_frame => {
                    backlog += bytes;
                    next_frame += every;
                }
                Some(_) => {}
                None => backlog = u64::MAX,
            }
            let app_limited = backlog < PACKET;
            let mut batch = false;
            while acks.front().is_some_and(|&(at, _)| at <= t) {
                let (_, sent) = acks.pop_front().unwrap();
                c.acked(t, sent, PACKET, app_limited, rtt);
                in_flight -= PACKET;
                batch = true;
            }
            if batch {
                c.on_end_acks(t, in_flight, app_limited, None);
                acked_any = true;
            }
            if acked_any {
                smallest = smallest.min(c.window());
            }
            while backlog >= PACKET && in_flight + PACKET <= c.window() {
                c.on_sent(t, PACKET, pn);
                pn += 1;
                backlog = backlog.saturating_sub(PACKET);
                in_flight += PACKET;
                free_at = match rate {
                    Some(r) => free_at.max(t) + Duration::from_secs_f64(PACKET as f64 / r),
                    None => t,
                };
                acks.push_back((free_at + rtt, t));
            }
        }
        smallest
    }

    #[test]
    fn a_frame_flow_keeps_its_window_from_the_first_burst_on() {
        // quinn's BBR cut this flow's window to 4 packets on the first burst
        // (ProbeRTT); the window here never goes below the initial one.
        let start = Instant::now();
        let mut c = DeliveryRate::new(240_000, start, MTU);
        let frames = Some((Duration::from_micros(33_333), 130_000));
        let smallest = simulate(&mut c, start, 15.0, None, Duration::from_millis(40), frames);
        assert!(smallest >= 240_000, "window fell to {smallest}");
        assert!(c.rate_bytes_per_s() > 0.0 && c.min_rtt().is_some());
    }

    #[test]
    fn the_window_follows_a_bottleneck_at_twice_its_bandwidth_delay_product() {
        let start = Instant::now();
        // A small initial window, so the measured model sizes the window, not the floor.
        let mut c = DeliveryRate::new(20 * PACKET, start, MTU);
        let (rate, rtt) = (2.5e6, Duration::from_millis(40));
        simulate(&mut c, start, 10.0, Some(rate), rtt, None);
        let measured = c.rate_bytes_per_s();
        assert!((measured / rate - 1.0).abs() < 0.1, "rate {measured} B/s against {rate}");
        let min_rtt = c.min_rtt().unwrap().as_secs_f64();
        assert!((0.039..0.045).contains(&min_rtt), "min RTT {min_rtt} s");
        // 2 × BDP = 200 kB: the queue it builds is one BDP, not the whole window.
        let w = c.window() as f64;
        assert!((180e3..225e3).contains(&w), "window {w}");
    }

    #[test]
    fn a_fast_path_is_measured_from_app_limited_bursts() {
        // Nothing limits the path: the bursts' own delivery rate is the estimate, and it only rises.
        let start = Instant::now();
        let mut c = DeliveryRate::new(20 * PACKET, start, MTU);
        simulate(&mut c, start, 3.0, None, Duration::from_millis(20), Some((Duration::from_micros(33_333), 100_000)));
        // 100 kB a frame, acked within one 20 ms round trip: at least 5 MB/s.
        assert!(c.rate_bytes_per_s() >= 4.5e6, "{}", c.rate_bytes_per_s());
        assert!(c.window() >= 180_000, "{}", c.window());
    }

    /// A controller that has seen one ack at a 40 ms round trip.
    fn warmed(initial: u64) -> (DeliveryRate, Instant) {
        let t0 = Instant::now();
        let mut c = DeliveryRate::new(initial, t0, MTU);
        let t = t0 + Duration::from_millis(40);
        c.on_sent(t0, PACKET, 0);
        c.acked(t, t0, PACKET, true, Duration::from_millis(40));
        c.on_end_acks(t, 0, true, None);
        (c, t)
    }

    #[test]
    fn passed_on_loss_drops_the_floor_to_the_model_then_it_grows_back() {
        let t0 = Instant::now();
        let mut c = DeliveryRate::new(1_000_000, t0, MTU);
        // A measured model: 5 MB/s over a 20 ms min RTT, so 2 × BDP = 200 kB.
        c.rate.update(t0, 5e6);
        c.min_rtt.update(t0, 0.02);
        c.smoothed_rtt = Duration::from_millis(40);
        c.on_end_acks(t0, 0, true, None);
        let near = |w: u64, want: f64| (w as f64 - want).abs() <= 2.0;
        assert_eq!(c.window(), 1_000_000, "the floor rules while nothing is congested");
        c.on_congestion_event(t0, t0, false, PACKET);
        // The floor falls to the model (200 kB) less 30 %; the rate to 85 %: the model's 170 kB rules.
        assert!(near(c.window(), 170_000.0), "{}", c.window());
        // The same burst of losses, 10 ms later: no second back-off.
        c.on_congestion_event(t0 + Duration::from_millis(10), t0, false, PACKET);
        assert!(near(c.window(), 170_000.0), "{}", c.window());
        // A round trip later it is a new event: 85 % again.
        c.on_congestion_event(t0 + Duration::from_millis(50), t0, false, PACKET);
        assert!(near(c.window(), 144_500.0), "{}", c.window());
        // Without loss the floor holds for FLOOR_QUIET, then grows back by a
        // quarter of the initial window a second, up to it and no further.
        let floor = 0.7 * 140_000.0;
        let mut now = t0 + Duration::from_millis(50);
        let mut at = |c: &mut DeliveryRate, ms: u64| {
            while now < t0 + Duration::from_millis(50 + ms) {
                now += Duration::from_millis(10);
                c.on_end_acks(now, 0, true, None);
            }
            c.floor
        };
        assert!((at(&mut c, 900) - floor).abs() < 1.0);
        let mid = at(&mut c, 3000);
        assert!((floor + 400_000.0..floor + 550_000.0).contains(&mid), "{mid}");
        assert_eq!(at(&mut c, 6000), 1_000_000.0);
        assert_eq!(c.window(), 1_000_000);
    }

    #[test]
    fn persistent_congestion_drops_to_the_minimum_window_and_forgets_the_rate() {
        let (mut c, t) = warmed(1_000_000);
        c.on_congestion_event(t, t, true, 10 * PACKET);
        assert_eq!(c.window(), 4 * MTU as u64);
        assert_eq!(c.rate_bytes_per_s(), 0.0);
        // The minimum follows the MTU.
        c.on_mtu_update(1400);
        assert_eq!(c.window(), 4 * 1400);
    }

    #[test]
    fn windowed_extreme_expires_old_buckets_but_keeps_its_last_value() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut max = WindowedExtreme::new(t0, Duration::from_millis(800), true);
        assert_eq!(max.get(t0), None);
        max.update(at(0), 5.0);
        max.update(at(250), 3.0);
        assert_eq!(max.get(at(300)), Some(5.0));
        // 5.0's bucket has left the window, 3.0's has not.
        assert_eq!(max.get(at(850)), Some(3.0));
        // Everything has left: the newest bucket's value stands until a new sample.
        assert_eq!(max.get(at(5000)), Some(3.0));
        max.update(at(5000), 1.0);
        assert_eq!(max.get(at(5000)), Some(1.0));
        max.scale(0.5);
        assert_eq!(max.get(at(5000)), Some(0.5));
        let mut min = WindowedExtreme::new(t0, Duration::from_millis(800), false);
        min.update(at(0), 0.04);
        min.update(at(10), 0.03);
        min.update(at(20), 0.05);
        assert_eq!(min.get(at(30)), Some(0.03));
        min.reset();
        assert_eq!(min.get(at(30)), None);
    }
}
