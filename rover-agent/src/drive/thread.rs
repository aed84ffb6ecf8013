//! The drive thread: applies the link's latest [`DriveOutput`] to a
//! [`DriveBackend`], and leaves the motors stopped however the agent ends.
//!
//! A latest-value slot sits between the async loop and the thread, so a slow
//! backend never delays a stop behind older twists. The stop guarantee:
//! - dropping the [`DriveThread`] (a normal return, an error return, a panic
//!   unwinding through the loop, a runtime dropping the loop's future)
//!   closes the slot and waits for the thread to write its final stop;
//! - a panic *inside* the backend unwinds through [`StopOnDrop`], which tries
//!   one last stop on the same backend;
//! - a panic anywhere else in the process (a tokio task, the source thread)
//!   latches every live drive thread to stop, once [`install_panic_stop`] has
//!   installed the panic hook (the `rover-agent` binary does); the loop sees
//!   [`DriveThread::latched`] and ends the run with an error.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::Duration;

use protocol::messages::{DriveState, Twist};
use protocol::session::DriveOutput;

use super::{ApplyInfo, DriveBackend};

/// The rover clock (µs) the thread stamps its own stops with.
pub type Clock = Arc<dyn Fn() -> u64 + Send + Sync>;

/// The value a stopped drive is told.
fn stop_output() -> DriveOutput {
    DriveOutput {
        twist: Twist::STOP,
        state: DriveState::WatchdogStop,
        command_sequence: None,
        frame_sequence: None,
        reason: None,
        valid_until_us: None,
    }
}

fn info_of(out: &DriveOutput) -> ApplyInfo {
    ApplyInfo {
        state: Some(out.state),
        command_sequence: out.command_sequence,
        frame_sequence: out.frame_sequence,
        reason: out.reason,
        valid_until_us: out.valid_until_us,
    }
}

/// The slot shared by the loop, the thread and the panic hook.
struct Slot {
    /// The newest output not yet applied, and whether the loop has finished.
    value: Mutex<(Option<(DriveOutput, u64)>, bool)>,
    ready: Condvar,
    /// Set by the panic hook: apply a stop, then nothing else. An atomic, so
    /// the hook never takes a lock a panicking thread may hold.
    latched: AtomicBool,
    /// The loop's timestamp of the newest output the thread has taken: a
    /// backend blocked in `apply` stops it advancing (see [`DriveThread::keeping_up`]).
    taken_us: AtomicU64,
}

/// Every live slot, for the panic hook.
static LIVE: Mutex<Vec<Weak<Slot>>> = Mutex::new(Vec::new());

/// Installs a panic hook (after the existing one) that stops every drive
/// thread in the process: a panic is a bug, and a buggy agent must not drive.
/// Call once, from a binary; tests that share a process should not.
pub fn install_panic_stop() {
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        previous(info);
        latch_all();
    }));
}

/// Latches every live drive thread to stop (what the panic hook does).
fn latch_all() {
    // try_lock, retried: another thread may be registering a slot (microseconds),
    // and blocking here could deadlock a panic in this very thread.
    for _ in 0..10_000 {
        match LIVE.try_lock() {
            Ok(live) => return latch(&live),
            Err(std::sync::TryLockError::Poisoned(p)) => return latch(p.get_ref()),
            Err(std::sync::TryLockError::WouldBlock) => std::thread::yield_now(),
        }
    }
}

fn latch(slots: &[Weak<Slot>]) {
    for s in slots.iter().filter_map(Weak::upgrade) {
        s.latched.store(true, Ordering::SeqCst);
        s.ready.notify_all();
    }
}

/// A backend that is told to stop when dropped, also while unwinding from a
/// panic in its own `apply`.
pub struct StopOnDrop {
    backend: Box<dyn DriveBackend>,
    now_us: Clock,
}

impl StopOnDrop {
    pub fn new(backend: Box<dyn DriveBackend>, now_us: Clock) -> Self {
        StopOnDrop { backend, now_us }
    }
    pub fn apply(&mut self, out: &DriveOutput, now_us: u64) -> Result<(), super::DriveError> {
        self.backend.apply_with(out.twist, now_us, &info_of(out))
    }
    pub fn name(&self) -> &'static str {
        self.backend.name()
    }
    /// Commands a stop, stamped with the clock.
    pub fn stop(&mut self) {
        let stop = stop_output();
        if let Err(e) = self.backend.apply_with(stop.twist, (self.now_us)(), &info_of(&stop)) {
            tracing::error!(backend = self.backend.name(), error = %e, "stop failed");
        }
    }
}

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The running drive thread. Dropping it stops the motors and joins the thread.
pub struct DriveThread {
    slot: Arc<Slot>,
    thread: Option<std::thread::JoinHandle<()>>,
    name: &'static str,
}

impl DriveThread {
    /// Starts the thread; `clock` stamps the stops it writes by itself.
    pub fn spawn(backend: Box<dyn DriveBackend>, clock: Clock) -> std::io::Result<Self> {
        let slot = Arc::new(Slot { value: Mutex::new((None, false)), ready: Condvar::new(), latched: AtomicBool::new(false), taken_us: AtomicU64::new(clock()) });
        if let Ok(mut live) = LIVE.lock() {
            live.retain(|w| w.strong_count() > 0);
            live.push(Arc::downgrade(&slot));
        }
        let name = backend.name();
        let s = slot.clone();
        let mut drive = StopOnDrop::new(backend, clock);
        let thread = std::thread::Builder::new().name("drive".into()).spawn(move || {
            let mut latched_applied = false;
            loop {
                let (item, closed) = {
                    let Ok(mut v) = s.value.lock() else { return };
                    // Timed wait: the panic hook notifies without the lock, so a wakeup can be missed.
                    while v.0.is_none() && !v.1 && (!s.latched.load(Ordering::SeqCst) || latched_applied) {
                        v = match s.ready.wait_timeout(v, Duration::from_millis(10)) {
                            Ok((v, _)) => v,
                            Err(_) => return,
                        };
                    }
                    (v.0.take(), v.1)
                };
                if closed {
                    return; // `drive` drops here: its final stop, after anything still pending.
                }
                if s.latched.load(Ordering::SeqCst) {
                    if !latched_applied {
                        latched_applied = true;
                        tracing::error!(backend = drive.name(), "panic in the agent: drive latched to stop");
                        drive.stop();
                    }
                } else if let Some((out, now)) = item {
                    s.taken_us.store(now, Ordering::SeqCst);
                    if let Err(e) = drive.apply(&out, now) {
                        tracing::error!(backend = drive.name(), error = %e, "drive failed");
                    }
                }
            }
        })?;
        Ok(DriveThread { slot, thread: Some(thread), name })
    }

    /// Hands the thread the newest output (replacing one not yet applied).
    pub fn put(&self, out: DriveOutput, now_us: u64) {
        if let Ok(mut v) = self.slot.value.lock() {
            v.0 = Some((out, now_us));
            self.slot.ready.notify_one();
        }
    }

    /// True once a panic somewhere in the process latched this drive to stop,
    /// or the drive thread itself died: the run must end.
    pub fn latched(&self) -> bool {
        self.slot.latched.load(Ordering::SeqCst) || self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Whether the thread took an output put at most `limit_us` before `now_us`,
    /// or has nothing waiting: false while the backend is stuck in `apply`.
    pub fn keeping_up(&self, now_us: u64, limit_us: u64) -> bool {
        let waiting = self.slot.value.lock().map(|v| v.0.is_some()).unwrap_or(true);
        !waiting || now_us.saturating_sub(self.slot.taken_us.load(Ordering::SeqCst)) <= limit_us
    }

    pub fn backend_name(&self) -> &'static str {
        self.name
    }

    /// Closes the slot, lets the thread write its final stop and joins it.
    pub fn stop_and_join(mut self) {
        self.finish();
    }

    fn finish(&mut self) {
        if let Ok(mut v) = self.slot.value.lock() {
            v.1 = true;
        }
        self.slot.ready.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for DriveThread {
    fn drop(&mut self) {
        self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::DriveError;
    use std::sync::atomic::AtomicUsize;

    /// Records what it is told; panics on the `panic_on`-th apply.
    struct Probe {
        seen: Arc<Mutex<Vec<f32>>>,
        applies: Arc<AtomicUsize>,
        panic_on: usize,
    }

    impl DriveBackend for Probe {
        fn name(&self) -> &'static str {
            "probe"
        }
        fn apply(&mut self, twist: Twist, _now_us: u64) -> Result<(), DriveError> {
            let n = self.applies.fetch_add(1, Ordering::SeqCst) + 1;
            if n == self.panic_on {
                panic!("probe backend fails on purpose");
            }
            self.seen.lock().unwrap().push(twist.linear_mps);
            Ok(())
        }
    }

    fn driving(v: f32) -> DriveOutput {
        DriveOutput { twist: Twist { linear_mps: v, angular_radps: 0.0 }, state: DriveState::Driving, command_sequence: Some(1), frame_sequence: Some(1), reason: None, valid_until_us: Some(1) }
    }

    fn probe(panic_on: usize) -> (Probe, Arc<Mutex<Vec<f32>>>) {
        let seen = Arc::new(Mutex::new(Vec::new()));
        (Probe { seen: seen.clone(), applies: Arc::new(AtomicUsize::new(0)), panic_on }, seen)
    }

    fn now() -> Clock {
        Arc::new(|| 7)
    }

    fn wait_until(mut f: impl FnMut() -> bool) {
        let t = std::time::Instant::now();
        while !f() {
            assert!(t.elapsed() < Duration::from_secs(5), "timed out");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn dropping_the_thread_stops_the_motors() {
        let (p, seen) = probe(0);
        let d = DriveThread::spawn(Box::new(p), now()).unwrap();
        d.put(driving(0.5), 1);
        wait_until(|| seen.lock().unwrap().contains(&0.5));
        drop(d);
        assert_eq!(seen.lock().unwrap().last(), Some(&0.0));
    }

    #[test]
    fn a_panic_unwinding_through_the_owner_stops_the_motors() {
        let (p, seen) = probe(0);
        let seen2 = seen.clone();
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
            let d = DriveThread::spawn(Box::new(p), now()).unwrap();
            d.put(driving(0.5), 1);
            wait_until(|| seen2.lock().unwrap().contains(&0.5));
            panic!("the agent loop fails on purpose");
        }));
        assert!(r.is_err());
        assert_eq!(seen.lock().unwrap().last(), Some(&0.0));
    }

    #[test]
    fn a_panicking_backend_is_told_to_stop_and_the_thread_reports_dead() {
        // The second apply panics; the unwind's StopOnDrop is the third.
        let (p, seen) = probe(2);
        let d = DriveThread::spawn(Box::new(p), now()).unwrap();
        d.put(driving(0.5), 1);
        wait_until(|| seen.lock().unwrap().contains(&0.5));
        d.put(driving(0.6), 2);
        wait_until(|| d.latched());
        assert_eq!(seen.lock().unwrap().as_slice(), &[0.5, 0.0]);
    }

    #[test]
    fn the_latch_stops_and_ignores_later_outputs() {
        let (p, seen) = probe(0);
        let d = DriveThread::spawn(Box::new(p), now()).unwrap();
        d.put(driving(0.5), 1);
        wait_until(|| seen.lock().unwrap().contains(&0.5));
        // What the panic hook does, for this slot only (other tests' slots run in this process).
        d.slot.latched.store(true, Ordering::SeqCst);
        wait_until(|| seen.lock().unwrap().last() == Some(&0.0));
        assert!(d.latched());
        d.put(driving(0.7), 3);
        std::thread::sleep(Duration::from_millis(30));
        assert!(!seen.lock().unwrap().contains(&0.7), "applied a twist after the latch");
    }

    /// A backend whose `apply` blocks until released (a wedged serial write).
    struct Blocking(Arc<(Mutex<bool>, Condvar)>);

    impl DriveBackend for Blocking {
        fn name(&self) -> &'static str {
            "blocking"
        }
        fn apply(&mut self, _: Twist, _: u64) -> Result<(), DriveError> {
            let (m, c) = &*self.0;
            let mut released = m.lock().unwrap();
            while !*released {
                released = c.wait(released).unwrap();
            }
            Ok(())
        }
    }

    #[test]
    fn a_backend_stuck_in_apply_is_reported_not_keeping_up() {
        let gate = Arc::new((Mutex::new(false), Condvar::new()));
        let d = DriveThread::spawn(Box::new(Blocking(gate.clone())), now()).unwrap();
        // Nothing waiting yet: keeping up whatever the time.
        assert!(d.keeping_up(u64::MAX, 1_000));
        d.put(driving(0.5), 1_000);
        // The thread takes it and blocks; the next output waits behind it.
        wait_until(|| d.slot.taken_us.load(Ordering::SeqCst) == 1_000);
        d.put(driving(0.6), 1_050);
        assert!(d.keeping_up(1_900, 1_000), "within the limit of the last take");
        assert!(!d.keeping_up(2_001, 1_000), "stuck past the limit");
        // Released: it takes the waiting output and keeps up again.
        *gate.0.lock().unwrap() = true;
        gate.1.notify_all();
        wait_until(|| d.keeping_up(10_000_000, 1_000));
    }
}
