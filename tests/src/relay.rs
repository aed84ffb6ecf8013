//! A UDP impairment relay on loopback: sits between one client and one
//! server and applies loss (independent or bursty, Gilbert–Elliott), delay,
//! jitter, reordering, duplication, a bandwidth cap and blackouts, per
//! direction, from a seeded RNG.
//!
//! ```text
//! client ──▶ relay.local_addr() ──[impair]──▶ upstream (server)
//! client ◀──────────────────────[impair]──── upstream
//! ```
//! The first address that sends to the relay is "the client"; a new client
//! address (a reconnect from a new port) replaces it.

use std::collections::BinaryHeap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// Impairments of one direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impairment {
    /// Probability a packet is dropped.
    pub loss: f64,
    /// Base one-way delay.
    pub delay: Duration,
    /// Uniform ± jitter around `delay`. Order is kept (a packet never leaves
    /// before the one ahead of it, as in a real radio queue); reordering is `reorder`'s job.
    pub jitter: Duration,
    /// Probability a packet is held back an extra `delay` and overtaken (explicit reordering).
    pub reorder: f64,
    /// Probability a packet is delivered twice.
    pub duplicate: f64,
    /// Extra delay of the second copy: a replay of an old datagram when long.
    pub duplicate_delay: Duration,
    /// Bandwidth cap in bit/s (None = unlimited); the queue in front of it holds `queue_ms` worth.
    pub rate_bps: Option<u64>,
    pub queue_ms: u64,
    /// Drop everything (a radio blackout).
    pub blackout: bool,
    /// Bursty loss on top of `loss` (None = independent losses only).
    pub burst: Option<GilbertElliott>,
}

/// Gilbert–Elliott bursty loss: a two-state Markov chain stepped once per
/// packet; in the bad state packets are lost with `loss_bad`, in the good
/// state with `loss_good`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GilbertElliott {
    pub p_good_to_bad: f64,
    pub p_bad_to_good: f64,
    pub loss_good: f64,
    pub loss_bad: f64,
}

impl GilbertElliott {
    /// Bursts of `mean_burst` packets on average, losing `loss_bad` of them,
    /// placed so the long-run loss is `average` (none in the good state).
    pub fn with_average(average: f64, mean_burst: f64, loss_bad: f64) -> Self {
        let p_bad_to_good = 1.0 / mean_burst.max(1.0);
        // Stationary share of the bad state: average / loss_bad = p_gb / (p_gb + p_bg).
        let pi_bad = (average / loss_bad).clamp(0.0, 0.99);
        let p_good_to_bad = pi_bad * p_bad_to_good / (1.0 - pi_bad);
        GilbertElliott { p_good_to_bad, p_bad_to_good, loss_good: 0.0, loss_bad }
    }

    /// The long-run loss rate.
    pub fn average(&self) -> f64 {
        let pi_bad = self.p_good_to_bad / (self.p_good_to_bad + self.p_bad_to_good);
        pi_bad * self.loss_bad + (1.0 - pi_bad) * self.loss_good
    }
}

impl Default for Impairment {
    fn default() -> Self {
        Impairment { loss: 0.0, delay: Duration::ZERO, jitter: Duration::ZERO, reorder: 0.0, duplicate: 0.0, duplicate_delay: Duration::ZERO, rate_bps: None, queue_ms: 100, blackout: false, burst: None }
    }
}

impl Impairment {
    /// The Wi-Fi profile of the issue: 5 % loss, 20 ± 10 ms delay.
    pub fn lossy_wifi() -> Self {
        Impairment { loss: 0.05, delay: Duration::from_millis(20), jitter: Duration::from_millis(10), ..Default::default() }
    }

    /// Bursty Wi-Fi: 5 % loss on average in bursts of ~5 packets (Gilbert–Elliott), 20 ± 10 ms.
    pub fn bursty_wifi() -> Self {
        Impairment { loss: 0.0, burst: Some(GilbertElliott::with_average(0.05, 5.0, 0.6)), ..Self::lossy_wifi() }
    }
}

/// Counters of one direction.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DirectionStats {
    pub received: u64,
    pub delivered: u64,
    pub lost: u64,
    pub queue_dropped: u64,
    pub blackout_dropped: u64,
    pub duplicated: u64,
}

struct Dir {
    imp: Impairment,
    stats: DirectionStats,
    rng: ChaCha8Rng,
    /// When the capped link finishes sending what is queued.
    link_free_at: Option<Instant>,
    /// Departure of the last in-order packet (FIFO under jitter).
    last_departure: Option<Instant>,
    /// Gilbert–Elliott state: in the bad state.
    bad: bool,
    /// The delay this relay added to each delivered packet (µs), the first
    /// `MAX_DELAY_SAMPLES`: the impairment's own share of any latency.
    delays_us: Vec<u32>,
}

/// Delay samples kept per direction (a 30 fps 848×480 stream sends ~4000 packets/s).
const MAX_DELAY_SAMPLES: usize = 1 << 20;

struct Shared {
    up: Mutex<Dir>,
    down: Mutex<Dir>,
    client: Mutex<Option<SocketAddr>>,
}

/// A running relay; dropped = stopped.
pub struct Relay {
    local_addr: SocketAddr,
    shared: Arc<Shared>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

#[derive(PartialEq, Eq)]
struct Scheduled {
    at: Instant,
    order: u64,
    to: SocketAddr,
    data: Vec<u8>,
}
impl Ord for Scheduled {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // Min-heap on (at, order).
        o.at.cmp(&self.at).then(o.order.cmp(&self.order))
    }
}
impl PartialOrd for Scheduled {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

impl Dir {
    fn new(imp: Impairment, seed: u64) -> Self {
        Dir { imp, stats: Default::default(), rng: ChaCha8Rng::seed_from_u64(seed), link_free_at: None, last_departure: None, bad: false, delays_us: Vec::new() }
    }

    /// Departure times for a packet (empty = dropped; two = duplicated).
    fn schedule(&mut self, len: usize, now: Instant) -> Vec<Instant> {
        self.stats.received += 1;
        let imp = self.imp;
        if imp.blackout {
            self.stats.blackout_dropped += 1;
            return vec![];
        }
        let burst_loss = imp.burst.is_some_and(|g| {
            let flip = if self.bad { g.p_bad_to_good } else { g.p_good_to_bad };
            if self.rng.gen_bool(flip.clamp(0.0, 1.0)) {
                self.bad = !self.bad;
            }
            self.rng.gen_bool((if self.bad { g.loss_bad } else { g.loss_good }).clamp(0.0, 1.0))
        });
        if burst_loss || self.rng.gen_bool(imp.loss.clamp(0.0, 1.0)) {
            self.stats.lost += 1;
            return vec![];
        }
        // Bandwidth cap: serialise behind what is queued; tail-drop past the queue limit.
        let mut depart = now;
        if let Some(rate) = imp.rate_bps {
            let free = self.link_free_at.unwrap_or(now).max(now);
            if free.duration_since(now) > Duration::from_millis(imp.queue_ms) {
                self.stats.queue_dropped += 1;
                return vec![];
            }
            let tx = Duration::from_secs_f64(len as f64 * 8.0 / rate as f64);
            depart = free + tx;
            self.link_free_at = Some(depart);
        }
        let rng = &mut self.rng;
        let last = &mut self.last_departure;
        let mut one = |rng: &mut ChaCha8Rng| {
            let j = imp.jitter.as_secs_f64();
            let jit = if j > 0.0 { rng.gen_range(-j..=j) } else { 0.0 };
            let at = depart + Duration::from_secs_f64((imp.delay.as_secs_f64() + jit).max(0.0));
            if rng.gen_bool(imp.reorder.clamp(0.0, 1.0)) {
                // Held back: later packets overtake it.
                return at + imp.delay.max(Duration::from_millis(5));
            }
            let at = last.map_or(at, |l| at.max(l));
            *last = Some(at);
            at
        };
        let mut out = vec![one(rng)];
        if rng.gen_bool(imp.duplicate.clamp(0.0, 1.0)) {
            self.stats.duplicated += 1;
            out.push(one(rng) + imp.duplicate_delay);
        }
        self.stats.delivered += out.len() as u64;
        for at in &out {
            if self.delays_us.len() < MAX_DELAY_SAMPLES {
                self.delays_us.push(at.saturating_duration_since(now).as_micros().min(u32::MAX as u128) as u32);
            }
        }
        out
    }
}

/// Kernel receive buffer of each relay socket (the endpoints' default `udp_buffer_kib`).
const RELAY_BUFFER_BYTES: usize = 4 << 20;

impl Relay {
    /// Starts a relay in front of `upstream` with the same impairment both ways.
    pub async fn start(upstream: SocketAddr, imp: Impairment, seed: u64) -> std::io::Result<Relay> {
        Self::start_asymmetric(upstream, imp, imp, seed).await
    }

    /// `up` applies client → server, `down` server → client.
    pub async fn start_asymmetric(upstream: SocketAddr, up: Impairment, down: Impairment, seed: u64) -> std::io::Result<Relay> {
        Self::start_with_socket_buffers(upstream, up, down, seed, Some(RELAY_BUFFER_BYTES)).await
    }

    /// [`Relay::start_asymmetric`] with the relay's own socket receive buffers
    /// of `buffer_bytes` (None: the kernel's default, for showing what that costs).
    pub async fn start_with_socket_buffers(upstream: SocketAddr, up: Impairment, down: Impairment, seed: u64, buffer_bytes: Option<usize>) -> std::io::Result<Relay> {
        // As large as the endpoints' own buffers: the relay emulates a radio
        // link, and the kernel dropping bursts while its task waits for a
        // core is no part of that link (up to 6 % extra loss in a 20 s bench run).
        let bind = || -> std::io::Result<Arc<UdpSocket>> {
            let addr = "127.0.0.1:0".parse().expect("loopback");
            let s = match buffer_bytes {
                Some(b) => link_io::endpoint::bind_udp(addr, b)?,
                None => std::net::UdpSocket::bind(addr)?,
            };
            s.set_nonblocking(true)?;
            Ok(Arc::new(UdpSocket::from_std(s)?))
        };
        let (front, back) = (bind()?, bind()?);
        let local_addr = front.local_addr()?;
        let shared = Arc::new(Shared {
            up: Mutex::new(Dir::new(up, seed)),
            down: Mutex::new(Dir::new(down, seed ^ 0x5eed)),
            client: Mutex::new(None),
        });
        let (up_tx, up_rx) = tokio::sync::mpsc::unbounded_channel::<Scheduled>();
        let (down_tx, down_rx) = tokio::sync::mpsc::unbounded_channel::<Scheduled>();
        let mut tasks = vec![];
        // client → relay front → schedule → back socket → upstream
        {
            let (front, shared) = (front.clone(), shared.clone());
            tasks.push(tokio::spawn(async move {
                let mut buf = vec![0u8; 65536];
                let mut order = 0u64;
                while let Ok((n, from)) = front.recv_from(&mut buf).await {
                    *shared.client.lock().unwrap() = Some(from);
                    let times = shared.up.lock().unwrap().schedule(n, Instant::now());
                    for at in times {
                        order += 1;
                        let _ = up_tx.send(Scheduled { at, order, to: upstream, data: buf[..n].to_vec() });
                    }
                }
            }));
        }
        {
            let (back, shared) = (back.clone(), shared.clone());
            tasks.push(tokio::spawn(async move {
                let mut buf = vec![0u8; 65536];
                let mut order = 0u64;
                while let Ok((n, from)) = back.recv_from(&mut buf).await {
                    if from != upstream {
                        continue;
                    }
                    let Some(client) = *shared.client.lock().unwrap() else { continue };
                    let times = shared.down.lock().unwrap().schedule(n, Instant::now());
                    for at in times {
                        order += 1;
                        let _ = down_tx.send(Scheduled { at, order, to: client, data: buf[..n].to_vec() });
                    }
                }
            }));
        }
        tasks.push(tokio::spawn(deliver(back, up_rx)));
        tasks.push(tokio::spawn(deliver(front, down_rx)));
        Ok(Relay { local_addr, shared, tasks })
    }

    /// Where clients should send.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Replaces both directions' impairments (keeps the RNG streams).
    pub fn set(&self, imp: Impairment) {
        self.shared.up.lock().unwrap().imp = imp;
        self.shared.down.lock().unwrap().imp = imp;
    }

    /// Starts or ends a blackout in both directions.
    pub fn set_blackout(&self, on: bool) {
        self.shared.up.lock().unwrap().imp.blackout = on;
        self.shared.down.lock().unwrap().imp.blackout = on;
    }

    /// The `q` quantile (nearest rank, 0..=1) of the delay the relay added to
    /// delivered packets, ms, (client → server, server → client): the floor under
    /// any latency measured through it. 0 for a direction that delivered nothing.
    pub fn added_delay_ms(&self, q: f64) -> (f64, f64) {
        let quantile = |d: &Mutex<Dir>| {
            let mut v: Vec<f64> = d.lock().unwrap().delays_us.iter().map(|&u| u as f64 / 1000.0).collect();
            v.sort_by(f64::total_cmp);
            if v.is_empty() { 0.0 } else { ground_station::live::percentile(&v, q) }
        };
        (quantile(&self.shared.up), quantile(&self.shared.down))
    }

    /// (client → server, server → client) counters.
    pub fn stats(&self) -> (DirectionStats, DirectionStats) {
        (self.shared.up.lock().unwrap().stats, self.shared.down.lock().unwrap().stats)
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

async fn deliver(sock: Arc<UdpSocket>, mut rx: tokio::sync::mpsc::UnboundedReceiver<Scheduled>) {
    let mut heap: BinaryHeap<Scheduled> = BinaryHeap::new();
    loop {
        let next_at = heap.peek().map(|s| s.at);
        tokio::select! {
            m = rx.recv() => match m {
                Some(s) => heap.push(s),
                None => return,
            },
            _ = async { tokio::time::sleep_until(next_at.unwrap()).await }, if next_at.is_some() => {
                let now = Instant::now();
                while heap.peek().is_some_and(|s| s.at <= now) {
                    let s = heap.pop().unwrap();
                    let _ = sock.send_to(&s.data, s.to).await;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_added_delay_of_every_delivered_packet_is_kept() {
        let mut d = Dir::new(Impairment::lossy_wifi(), 3);
        let t0 = Instant::now();
        for i in 0..2000 {
            d.schedule(1200, t0 + Duration::from_millis(i));
        }
        assert_eq!(d.delays_us.len() as u64, d.stats.delivered);
        // 20 ± 10 ms, and held in order: never more than the largest jitter, 1 ms apart.
        assert!(d.delays_us.iter().all(|&u| (10_000..=30_000).contains(&u)), "{:?}", d.delays_us.iter().max());
        let mut v: Vec<f64> = d.delays_us.iter().map(|&u| u as f64).collect();
        v.sort_by(f64::total_cmp);
        let p99 = ground_station::live::percentile(&v, 0.99);
        assert!(p99 > 28_000.0, "p99 {p99} µs of 20 ± 10 ms");
    }

    #[test]
    fn schedule_is_seeded_and_applies_loss_and_cap() {
        let mk = |imp| Dir::new(imp, 7);
        let now = Instant::now();
        let mut a = mk(Impairment::lossy_wifi());
        let mut b = mk(Impairment::lossy_wifi());
        let ta: Vec<_> = (0..1000).map(|_| a.schedule(1200, now)).collect();
        let tb: Vec<_> = (0..1000).map(|_| b.schedule(1200, now)).collect();
        assert_eq!(ta, tb, "same seed, different schedule");
        assert!((30..=70).contains(&a.stats.lost), "5 % loss gave {}", a.stats.lost);
        let all: Vec<_> = ta.iter().flatten().collect();
        for t in &all {
            let d = t.duration_since(now);
            assert!(d >= Duration::from_millis(10) && d <= Duration::from_millis(30), "{d:?}");
        }
        assert!(all.windows(2).all(|w| w[0] <= w[1]), "jitter reordered packets");
        // Explicit reordering does.
        let mut r = mk(Impairment { reorder: 0.2, delay: Duration::from_millis(5), ..Default::default() });
        let tr: Vec<_> = (0..200).flat_map(|_| r.schedule(100, now)).collect();
        assert!(tr.windows(2).any(|w| w[0] > w[1]), "reorder had no effect");
        // 1 Mbit/s cap, 100 ms queue: about 100 ms / 9.6 ms per packet fit, the rest are dropped.
        let mut c = mk(Impairment { rate_bps: Some(1_000_000), ..Default::default() });
        let sent = (0..100).filter(|_| !c.schedule(1200, now).is_empty()).count();
        assert!((10..=12).contains(&sent), "{sent} packets passed the cap");
        let mut d = mk(Impairment { blackout: true, ..Default::default() });
        assert!(d.schedule(10, now).is_empty());
    }

    #[test]
    fn gilbert_elliott_loss_is_bursty_at_the_stated_average() {
        let g = GilbertElliott::with_average(0.05, 5.0, 0.6);
        assert!((g.average() - 0.05).abs() < 1e-9, "{g:?}");
        let mut d = Dir::new(Impairment { burst: Some(g), ..Default::default() }, 3);
        let now = Instant::now();
        let lost: Vec<bool> = (0..200_000).map(|_| d.schedule(100, now).is_empty()).collect();
        let rate = lost.iter().filter(|&&l| l).count() as f64 / lost.len() as f64;
        assert!((0.045..=0.055).contains(&rate), "average loss {rate}");
        // Bursty: a loss is followed by another far more often than the average rate.
        let pairs = lost.windows(2).filter(|w| w[0]).count() as f64;
        let follow = lost.windows(2).filter(|w| w[0] && w[1]).count() as f64 / pairs;
        assert!(follow > 0.3, "P(loss | loss) = {follow}: not bursty");
    }
}
