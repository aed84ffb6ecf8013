//! What the station knows now about each rover, for those who look: the
//! dashboard, `/metrics`, the Foxglove server and the periodic status line.
//!
//! The link writes ([`RoverLive`], one per connection, from the connection's
//! own task); readers take a [`Snapshot`] when they want one, so a slow
//! reader never holds the link up. The operator's stop and goal are kept here
//! per rover id, not per connection: a rover that reconnects while stopped
//! stays stopped.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use protocol::messages::{DriveState, Telemetry};
use serde::Serialize;
use tokio::sync::watch;

use crate::view::FrameView;

/// The `q` quantile (nearest rank) of sorted values; NaN when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Something that wants every processed frame's view as it comes (the
/// Foxglove server, an MCAP recording). Called on the link's task: keep it short.
pub trait ViewSink: Send + Sync {
    fn frame(&self, rover_id: &str, view: &FrameView);
}

/// Bin edges of the capture → command latency histogram (ms); the last bin is
/// everything from the last edge up.
pub const LATENCY_EDGES_MS: [f64; 12] = [0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 75.0, 100.0, 150.0, 250.0];
/// Latencies kept for the quantiles, and the window of the rates (fps, bitrate).
const RECENT_LATENCIES: usize = 300;
const RATE_WINDOW_US: u64 = 2_000_000;

/// What the operator wants of one rover.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct OperatorState {
    /// Hold the rover stopped (every command is an `OperatorStop`).
    pub stop: bool,
    /// The goal set from the dashboard (odometry frame); None keeps the
    /// processor's own (the config's).
    pub goal: Option<GoalRequest>,
}

/// A goal the operator set, or cleared.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum GoalRequest {
    At([f32; 2]),
    Cleared,
}

impl GoalRequest {
    pub fn point(self) -> Option<[f32; 2]> {
        match self {
            GoalRequest::At(p) => Some(p),
            GoalRequest::Cleared => None,
        }
    }
}

/// The link panel of one rover.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LinkPanel {
    pub rtt_ms: Option<f64>,
    /// Frames the rover sent that never arrived whole, between its last two reports (%).
    pub loss_pct: Option<f64>,
    /// Frame payload received over the last 2 s (kbit/s).
    pub bitrate_kbps: Option<f64>,
    /// Frames processed over the last 2 s, per second.
    pub fps: f64,
    /// Capture → received of the last processed frame (ms).
    pub frame_age_ms: Option<f64>,
    pub latency_p50_ms: Option<f64>,
    pub latency_p99_ms: Option<f64>,
    pub latency_hist: LatencyHistogram,
    pub degradation_level: Option<u8>,
    pub drive_state: Option<DriveState>,
    pub frames_received: u64,
    pub frames_processed: u64,
    pub frames_skipped: u64,
    pub commands_sent: u64,
    /// Times the rover reported a watchdog stop (a report after driving).
    pub watchdog_stops: u64,
}

/// Capture → command latencies since the rover connected.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyHistogram {
    pub edges_ms: Vec<f64>,
    pub counts: Vec<u64>,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram { edges_ms: LATENCY_EDGES_MS.to_vec(), counts: vec![0; LATENCY_EDGES_MS.len()] }
    }
}

impl LatencyHistogram {
    fn add(&mut self, ms: f64) {
        let bin = self.edges_ms.iter().rposition(|&e| ms >= e).unwrap_or(0);
        self.counts[bin] += 1;
    }
}

/// One rover, as shown.
#[derive(Debug, Clone, Serialize)]
pub struct RoverSnapshot {
    pub id: String,
    pub camera: String,
    /// The rover's address (none for a replay).
    pub remote: Option<SocketAddr>,
    pub connected: bool,
    pub operator_stop: bool,
    /// The goal planned towards: the operator's, else the last frame's.
    pub goal: Option<[f32; 2]>,
    pub frame: Option<Arc<FrameView>>,
    pub link: LinkPanel,
}

/// Every rover the station has seen since it started.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    pub station_id: String,
    pub uptime_s: f64,
    pub rovers: Vec<RoverSnapshot>,
}

#[derive(Debug)]
struct Entry {
    camera: String,
    remote: Option<SocketAddr>,
    /// Connections open under this id (a reconnect may overlap the old one's end).
    connections: u32,
    frame: Option<Arc<FrameView>>,
    panel: LinkPanel,
    latencies: VecDeque<f64>,
    /// (received µs since start, payload bytes) of frames received recently.
    arrivals: VecDeque<(u64, usize)>,
    processed: VecDeque<u64>,
    /// Rover's frames_sent and our frames_received at its previous report.
    last_report: Option<(u64, u64)>,
    operator: watch::Sender<OperatorState>,
}

impl Entry {
    fn new() -> Self {
        Entry {
            camera: String::new(),
            remote: None,
            connections: 0,
            frame: None,
            panel: LinkPanel::default(),
            latencies: VecDeque::new(),
            arrivals: VecDeque::new(),
            processed: VecDeque::new(),
            last_report: None,
            operator: watch::channel(OperatorState::default()).0,
        }
    }

    fn snapshot(&self, id: &str, now_us: u64) -> RoverSnapshot {
        let mut link = self.panel.clone();
        let recent = |q: &VecDeque<u64>| q.iter().filter(|&&t| now_us.saturating_sub(t) <= RATE_WINDOW_US).count();
        link.fps = recent(&self.processed) as f64 / (RATE_WINDOW_US as f64 * 1e-6);
        let bytes: usize = self.arrivals.iter().filter(|(t, _)| now_us.saturating_sub(*t) <= RATE_WINDOW_US).map(|(_, b)| b).sum();
        link.bitrate_kbps = (!self.arrivals.is_empty()).then(|| bytes as f64 * 8.0 / 1000.0 / (RATE_WINDOW_US as f64 * 1e-6));
        let mut sorted: Vec<f64> = self.latencies.iter().copied().collect();
        sorted.sort_by(f64::total_cmp);
        let q = |p: f64| (!sorted.is_empty()).then(|| percentile(&sorted, p));
        link.latency_p50_ms = q(0.5);
        link.latency_p99_ms = q(0.99);
        let op = *self.operator.borrow();
        RoverSnapshot {
            id: id.to_string(),
            camera: self.camera.clone(),
            remote: self.remote,
            connected: self.connections > 0,
            operator_stop: op.stop,
            goal: match op.goal {
                Some(g) => g.point(),
                None => self.frame.as_ref().and_then(|f| f.goal),
            },
            frame: self.frame.clone(),
            link,
        }
    }
}

struct Inner {
    station_id: String,
    rovers: BTreeMap<String, Entry>,
    sinks: Vec<Arc<dyn ViewSink>>,
}

/// The registry; cheap to clone (one shared state).
#[derive(Clone)]
pub struct LiveRovers {
    inner: Arc<Mutex<Inner>>,
    started: Instant,
}

/// Why an operator request was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OperatorError {
    #[error("no rover {0:?} has connected to this station")]
    UnknownRover(String),
    #[error("goal {0:?}: must be finite")]
    BadGoal([f32; 2]),
}

impl LiveRovers {
    pub fn new(station_id: &str) -> Self {
        LiveRovers { inner: Arc::new(Mutex::new(Inner { station_id: station_id.to_string(), rovers: BTreeMap::new(), sinks: Vec::new() })), started: Instant::now() }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic elsewhere while holding it leaves plain data: still usable.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn now_us(&self) -> u64 {
        self.started.elapsed().as_micros() as u64
    }

    /// Adds a sink that gets every processed frame's view from now on.
    pub fn add_sink(&self, sink: Arc<dyn ViewSink>) {
        self.lock().sinks.push(sink);
    }

    /// A rover's connection was accepted; the returned handle reports for it
    /// and marks it disconnected when dropped.
    pub fn connect(&self, rover_id: &str, camera: &str, remote: Option<SocketAddr>) -> RoverLive {
        let mut g = self.lock();
        let e = g.rovers.entry(rover_id.to_string()).or_insert_with(Entry::new);
        e.camera = camera.to_string();
        e.remote = remote;
        e.connections += 1;
        e.last_report = None;
        let operator = e.operator.subscribe();
        RoverLive { rovers: self.clone(), rover_id: rover_id.to_string(), operator }
    }

    /// Everything now.
    pub fn snapshot(&self) -> Snapshot {
        let now = self.now_us();
        let g = self.lock();
        Snapshot {
            station_id: g.station_id.clone(),
            uptime_s: now as f64 * 1e-6,
            rovers: g.rovers.iter().map(|(id, e)| e.snapshot(id, now)).collect(),
        }
    }

    /// Whether the operator holds `rover_id` stopped.
    pub fn operator_stop(&self, rover_id: &str) -> bool {
        self.lock().rovers.get(rover_id).is_some_and(|e| e.operator.borrow().stop)
    }

    /// Holds or releases the operator's stop of `rover_id`.
    pub fn set_stop(&self, rover_id: &str, stop: bool) -> Result<(), OperatorError> {
        self.operate(rover_id, |s| s.stop = stop)
    }

    /// Sets or clears the operator's goal of `rover_id` (odometry frame).
    pub fn set_goal(&self, rover_id: &str, goal: GoalRequest) -> Result<(), OperatorError> {
        if let GoalRequest::At(p) = goal {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(OperatorError::BadGoal(p));
            }
        }
        self.operate(rover_id, |s| s.goal = Some(goal))
    }

    fn operate(&self, rover_id: &str, f: impl FnOnce(&mut OperatorState)) -> Result<(), OperatorError> {
        let g = self.lock();
        let e = g.rovers.get(rover_id).ok_or_else(|| OperatorError::UnknownRover(rover_id.chars().take(64).collect()))?;
        e.operator.send_modify(f);
        tracing::info!(rover = %rover_id, operator = ?*e.operator.borrow(), "operator request");
        Ok(())
    }

    fn with<R>(&self, rover_id: &str, f: impl FnOnce(&mut Entry, u64) -> R) -> Option<R> {
        let now = self.now_us();
        let mut g = self.lock();
        g.rovers.get_mut(rover_id).map(|e| f(e, now))
    }
}

/// One connection's reporter (see [`LiveRovers::connect`]).
pub struct RoverLive {
    rovers: LiveRovers,
    rover_id: String,
    /// The operator's wishes for this rover; the connection acts on changes.
    pub operator: watch::Receiver<OperatorState>,
}

impl RoverLive {
    pub fn rover_id(&self) -> &str {
        &self.rover_id
    }

    /// A whole frame arrived (`payload_bytes` of it).
    pub fn frame_received(&self, payload_bytes: usize) {
        self.rovers.with(&self.rover_id, |e, now| {
            e.panel.frames_received += 1;
            e.arrivals.push_back((now, payload_bytes));
            while e.arrivals.front().is_some_and(|(t, _)| now.saturating_sub(*t) > RATE_WINDOW_US) {
                e.arrivals.pop_front();
            }
        });
    }

    /// A frame was processed, with its capture → received and capture →
    /// command times (ms) where the clock offset is known; its view replaces the last one.
    pub fn frame_processed(&self, capture_to_received_ms: Option<f64>, capture_to_command_ms: Option<f64>, view: Option<Arc<FrameView>>) {
        if let Some(v) = &view {
            // Outside the lock: a sink must not hold up the dashboard's readers.
            let sinks = self.rovers.lock().sinks.clone();
            for s in sinks {
                s.frame(&self.rover_id, v);
            }
        }
        self.rovers.with(&self.rover_id, |e, now| {
            e.panel.frames_processed += 1;
            e.processed.push_back(now);
            while e.processed.front().is_some_and(|t| now.saturating_sub(*t) > RATE_WINDOW_US) {
                e.processed.pop_front();
            }
            if let Some(ms) = capture_to_command_ms {
                e.panel.latency_hist.add(ms);
                e.latencies.push_back(ms);
                if e.latencies.len() > RECENT_LATENCIES {
                    e.latencies.pop_front();
                }
            }
            e.panel.frame_age_ms = capture_to_received_ms;
            if view.is_some() {
                e.frame = view;
            }
        });
    }

    pub fn frame_skipped(&self) {
        self.rovers.with(&self.rover_id, |e, _| e.panel.frames_skipped += 1);
    }

    pub fn command_sent(&self) {
        self.rovers.with(&self.rover_id, |e, _| e.panel.commands_sent += 1);
    }

    /// The rover's status report. Returns true when it reports a watchdog stop
    /// it was not in before (for the log and the counter).
    pub fn telemetry(&self, t: &Telemetry) -> bool {
        self.rovers
            .with(&self.rover_id, |e, _| {
                let p = &mut e.panel;
                p.rtt_ms = (t.link.rtt_us > 0).then(|| t.link.rtt_us as f64 / 1000.0);
                let sent = t.link.frames_sent;
                if let Some((sent0, rx0)) = e.last_report {
                    let (ds, dr) = (sent.saturating_sub(sent0), p.frames_received.saturating_sub(rx0));
                    if ds > 0 {
                        p.loss_pct = Some(100.0 * ds.saturating_sub(dr) as f64 / ds as f64);
                    }
                }
                e.last_report = Some((sent, p.frames_received));
                p.degradation_level = Some(t.degradation_level);
                let newly_watchdog = t.drive_state == DriveState::WatchdogStop && p.drive_state.is_some_and(|s| s != DriveState::WatchdogStop);
                if newly_watchdog {
                    p.watchdog_stops += 1;
                }
                p.drive_state = Some(t.drive_state);
                newly_watchdog
            })
            .unwrap_or(false)
    }

    /// A status line's worth of this rover (fps, p99, loss, level, obstacles).
    pub fn status(&self) -> Option<RoverSnapshot> {
        let now = self.rovers.now_us();
        let g = self.rovers.lock();
        g.rovers.get(&self.rover_id).map(|e| e.snapshot(&self.rover_id, now))
    }
}

impl Drop for RoverLive {
    fn drop(&mut self) {
        self.rovers.with(&self.rover_id, |e, _| {
            e.connections = e.connections.saturating_sub(1);
            if e.connections == 0 {
                e.panel.drive_state = None;
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::messages::{LinkStats, Twist};

    fn telemetry(sent: u64, state: DriveState) -> Telemetry {
        Telemetry {
            time_us: 0,
            drive_state: state,
            applied: Twist::STOP,
            battery_v: None,
            link: LinkStats { frames_sent: sent, rtt_us: 2500, ..Default::default() },
            last_latency: None,
            degradation_level: 1,
        }
    }

    #[test]
    fn the_panel_counts_latency_loss_and_watchdog_stops() {
        let live = LiveRovers::new("st");
        let r = live.connect("r", "cam", "127.0.0.1:1".parse().ok());
        for ms in [3.0, 12.0, 12.5, 400.0] {
            r.frame_received(1000);
            r.frame_processed(Some(ms / 2.0), Some(ms), None);
        }
        assert!(!r.telemetry(&telemetry(10, DriveState::Driving)));
        // 10 more sent, 4 more received: 60 % lost.
        for _ in 0..4 {
            r.frame_received(1000);
        }
        assert!(r.telemetry(&telemetry(20, DriveState::WatchdogStop)), "a new watchdog stop is reported");
        assert!(!r.telemetry(&telemetry(20, DriveState::WatchdogStop)), "the same stop is counted once");
        let s = &live.snapshot().rovers[0];
        assert!(s.connected);
        let l = &s.link;
        assert_eq!(l.latency_hist.counts.iter().sum::<u64>(), 4);
        assert_eq!(l.latency_hist.counts[0], 1, "3 ms is in [0, 5)");
        assert_eq!(l.latency_hist.counts[2], 2, "12 and 12.5 ms are in [10, 15)");
        assert_eq!(*l.latency_hist.counts.last().unwrap(), 1, "400 ms is in the last bin");
        assert_eq!(l.latency_p50_ms, Some(12.5));
        assert_eq!(l.latency_p99_ms, Some(400.0));
        assert_eq!(l.loss_pct, Some(60.0));
        assert_eq!((l.rtt_ms, l.degradation_level, l.watchdog_stops), (Some(2.5), Some(1), 1));
        assert_eq!((l.frames_received, l.frames_processed), (8, 4));
        assert!(l.bitrate_kbps.unwrap() > 0.0 && l.fps > 0.0);
        drop(r);
        assert!(!live.snapshot().rovers[0].connected);
    }

    #[test]
    fn operator_wishes_outlive_a_reconnect_and_unknown_rovers_are_refused() {
        let live = LiveRovers::new("st");
        assert_eq!(live.set_stop("ghost", true), Err(OperatorError::UnknownRover("ghost".into())));
        let r = live.connect("r", "cam", "127.0.0.1:1".parse().ok());
        live.set_stop("r", true).unwrap();
        assert!(r.operator.borrow().stop);
        assert!(matches!(live.set_goal("r", GoalRequest::At([f32::NAN, 0.0])), Err(OperatorError::BadGoal(_))));
        live.set_goal("r", GoalRequest::At([2.0, 1.0])).unwrap();
        drop(r);
        let again = live.connect("r", "cam", "127.0.0.1:2".parse().ok());
        let op = *again.operator.borrow();
        assert!(op.stop, "the stop must hold over a reconnect");
        assert_eq!(op.goal, Some(GoalRequest::At([2.0, 1.0])));
        let s = &live.snapshot().rovers[0];
        assert_eq!((s.operator_stop, s.goal), (true, Some([2.0, 1.0])));
        live.set_stop("r", false).unwrap();
        assert!(!again.operator.borrow().stop);
    }
}
