//! The rover and station sessions together, on virtual time, over links
//! that lose, delay, reorder, duplicate and black out ([`pair::Pair`]).
//!
//! Every test runs over many seeds; a failure names its seed. Tolerances
//! come from the configs' documented meaning (timeouts, hold times, jitter
//! bounds), not from numbers observed in a run.

mod pair;

use pair::{ConnEvent, Decide, Dir, DriveRecord, FrameFate, LinkConfig, Pair, PairConfig, MS, SEC, SPIN_POLL_US, T0};
use protocol::frame_fec::FecParams;
use protocol::messages::{CodecId, DriveState, SteerReason, Twist};
use protocol::session::{CommandReject, FrameCarriage, JobOutcome, RoverLinkState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What the processor commands on every frame.
const TWIST: Twist = Twist { linear_mps: 0.5, angular_radps: 0.1 };

fn clear_path() -> Decide {
    Box::new(|_| JobOutcome::Decided { twist: TWIST, reason: SteerReason::Clear, obstacles: 0 })
}

/// A pair whose two links are clean, `ms` ± `jitter_ms` each way.
fn clean_links(seed: u64, ms: u64, jitter_ms: u64) -> PairConfig {
    let mut cfg = PairConfig::new(seed);
    cfg.s2r = LinkConfig::clean(ms, jitter_ms);
    cfg.r2s = LinkConfig::clean(ms, jitter_ms);
    cfg
}

fn is_driving(d: Option<&DriveRecord>) -> bool {
    d.is_some_and(|d| d.out.state == DriveState::Driving && d.out.twist == TWIST)
}

/// The first drive change at or after `from` that is not driving on `TWIST`.
fn first_stop_after(p: &Pair, from: u64) -> Option<DriveRecord> {
    p.trace.drive.iter().find(|d| d.at >= from && d.out.twist != TWIST).cloned()
}

/// Checks the rover's first stop after `from` (when the station's commands
/// stopped reaching it) came exactly when the last command it accepted ran
/// out: `command_timeout` after that command arrived, or the command's own
/// expiry when earlier. Returns the stop and whether it was the expiry.
fn assert_stopped_at_deadline(p: &Pair, from: u64, ctx: &str) -> (DriveRecord, bool) {
    let stop =
        first_stop_after(p, from).unwrap_or_else(|| panic!("{ctx}: the rover never stopped after {from}\n{}", p.describe(from - 100 * MS, from + 2 * SEC)));
    let last =
        p.trace.commands_rx.iter().rev().find(|c| c.at <= stop.at && c.result.is_ok()).unwrap_or_else(|| panic!("{ctx}: no command accepted before the stop"));
    let watchdog = last.rover_us + last.timeout_us;
    let deadline = watchdog.min(last.cmd.expires_rover_us);
    assert_eq!(
        stop.rover_us,
        deadline,
        "{ctx}: stop at rover {} but command {} (arrived {}, expires {}, timeout {}) ran out at {deadline}\n{}",
        stop.rover_us,
        last.cmd.sequence,
        last.rover_us,
        last.cmd.expires_rover_us,
        last.timeout_us,
        p.describe(stop.at - 400 * MS, stop.at + 10 * MS)
    );
    // Never later than the configured watchdog after the arrival.
    assert!(deadline <= last.rover_us + p.cfg.rover.command_timeout_ms * MS, "{ctx}: watchdog longer than configured");
    assert_eq!(stop.out.twist, Twist::STOP, "{ctx}: {:?}", stop.out);
    assert_eq!(stop.out.state, DriveState::WatchdogStop, "{ctx}: {:?}", stop.out);
    (stop, last.cmd.expires_rover_us < watchdog)
}

/// Both ends' clock-offset estimates against the truth: the best sample's
/// one-way delays differ by at most `rtt − 2·latency`, and by at most the
/// jitter, so the offset (half that difference) is within half of either.
fn check_offsets(p: &Pair, latency: u64, jitter: u64, ctx: &str) {
    let truth = p.true_offset_us();
    for (who, clock, want) in [("station", p.station().map(|s| s.clock()), truth), ("rover", Some(p.rover().clock()), -truth)] {
        let clock = clock.unwrap_or_else(|| panic!("{ctx}: no station session"));
        let est = clock.offset_us().unwrap_or_else(|| panic!("{ctx}: {who} has no offset estimate"));
        let rtt = clock.rtt_us().unwrap_or_else(|| panic!("{ctx}: {who} has no rtt"));
        let err = est.abs_diff(want);
        assert!(err <= rtt.saturating_sub(2 * latency) / 2 + 1, "{ctx}: {who} offset off by {err} µs with best rtt {rtt}");
        assert!(err <= jitter / 2 + 1, "{ctx}: {who} offset off by {err} µs (jitter {jitter})");
    }
}

/// Test 1: The handshake completes in four one-way trips, and with clock offsets
/// of ±5 s and jittery links both ends' `ClockSync` estimates are right
/// within what the min-RTT sample allows (half its round trip's excess over
/// the base latency, and at most half the jitter), and the rover accepts the
/// commands stamped with it.
#[test]
fn handshake_and_clock_offset() {
    for seed in 0..40 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let sign = if seed % 2 == 0 { 1 } else { -1 };
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = sign * (5 * SEC as i64 + rng.gen_range(-(SEC as i64) / 2..SEC as i64 / 2));
        cfg.station_clock_offset_us = rng.gen_range(-(SEC as i64)..SEC as i64);
        let (latency, jitter) = (20 * MS, 8 * MS);
        cfg.r2s = LinkConfig { latency_us: latency, jitter_us: jitter, ..Default::default() };
        cfg.s2r = cfg.r2s.clone();
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        // A short warm-up (the first pings go 8× as often), and later.
        p.run_until(T0 + SEC);
        check_offsets(&p, latency, jitter, &format!("{ctx} at 1 s"));
        p.run_until(T0 + 3 * SEC);
        check_offsets(&p, latency, jitter, &format!("{ctx} at 3 s"));

        let connected = p.trace.conn.iter().find(|c| matches!(c.event, ConnEvent::Connected(_))).unwrap_or_else(|| panic!("{ctx}: never connected"));
        // Initial, its answer, Hello, HelloReply.
        assert!(connected.at <= T0 + 4 * (latency + jitter), "{ctx}: connected only at {}", connected.at - T0);
        assert!(p.connected(), "{ctx}: {:?}", p.rover().state());

        let ok = p.trace.commands_rx.iter().filter(|c| c.result.is_ok()).count();
        assert!(ok > 50, "{ctx}: only {ok} commands accepted");
        // Jitter reorders, so older commands are refused; nothing else may be.
        for c in &p.trace.commands_rx {
            assert!(matches!(c.result, Ok(()) | Err(CommandReject::NotNewer { .. })), "{ctx}: command {:?} refused: {:?}", c.cmd, c.result);
        }
        assert!(is_driving(p.drive_at(p.now)), "{ctx}: not driving at the end: {:?}", p.drive_at(p.now));
        p.assert_safe(&ctx);
    }
}

/// Test 2a: With a healthy link the rover drives the commanded twist; when the
/// station→rover link blacks out, it stops exactly when the last accepted
/// command runs out (watchdog after its arrival: the default TTL is longer),
/// not a poll later, and drives again once commands come back.
#[test]
fn watchdog_stops_exactly_at_the_deadline() {
    for seed in 0..30 {
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = 3 * SEC as i64;
        cfg.s2r = LinkConfig::clean(10, 4);
        cfg.r2s = LinkConfig::clean(10, 4);
        let (b0, b1) = (T0 + 3 * SEC + seed * 7 * MS, T0 + 3 * SEC + 600 * MS + seed * 7 * MS);
        cfg.s2r.blackouts = vec![(b0, b1)];
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        p.run_until(b0);
        assert!(is_driving(p.drive_at(b0)), "{ctx}: not driving before the blackout: {:?}", p.drive_at(b0));
        p.run_until(b1 + 500 * MS);
        let (stop, by_expiry) = assert_stopped_at_deadline(&p, b0, &ctx);
        assert!(!by_expiry, "{ctx}: TTL {} ms should outlast the watchdog", p.cfg.station.command_ttl_ms);
        assert!(stop.at <= b0 + p.cfg.s2r.max_delay_us() + p.cfg.rover.command_timeout_ms * MS, "{ctx}: stopped late");
        // Commands flow again: the next repeat plus one trip.
        let back = b1 + p.cfg.station.command_interval_ms * MS + p.cfg.s2r.max_delay_us();
        assert!(is_driving(p.drive_at(back)), "{ctx}: not driving again by {}\n{}", back - T0, p.describe(b1, back));
        p.assert_safe(&ctx);
    }
}

/// Test 2b: A command's own TTL shorter than the watchdog: the stop comes at its
/// `expires_rover_us`, exactly.
#[test]
fn short_ttl_stops_at_the_commands_expiry() {
    for seed in 0..30 {
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = -4 * SEC as i64;
        cfg.station.command_ttl_ms = 100;
        cfg.s2r = LinkConfig::clean(10, 4);
        cfg.r2s = LinkConfig::clean(10, 4);
        let b0 = T0 + 2 * SEC + seed * 11 * MS;
        cfg.s2r.blackouts = vec![(b0, b0 + 700 * MS)];
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        p.run_until(b0);
        assert!(is_driving(p.drive_at(b0)), "{ctx}: not driving before the blackout");
        p.run_until(b0 + SEC);
        let (_, by_expiry) = assert_stopped_at_deadline(&p, b0, &ctx);
        assert!(by_expiry, "{ctx}: a 100 ms TTL should run out before the 250 ms watchdog");
        p.assert_safe(&ctx);
    }
}

/// Test 2c: The station's processor hangs (frames keep arriving, no decision
/// comes): the station repeats the last decision only "while its frame
/// arrived within `frame_fresh_ms`" (`StationSessionConfig`), then sends
/// stale-frame stops, so the rover must be stopped by the hang +
/// `frame_fresh_ms` + one command interval + one trip + the watchdog.
#[test]
fn hung_processor_stops_the_rover() {
    for seed in 0..20 {
        let cfg = clean_links(seed, 10, 4);
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        let hang = T0 + 2 * SEC + seed * 13 * MS;
        p.run_until(hang);
        assert!(is_driving(p.drive_at(hang)), "{ctx}: not driving before the hang");
        p.processor_hung = true;
        let s = &p.cfg.station;
        let bound = hang + (s.frame_fresh_ms + s.command_interval_ms + p.cfg.rover.command_timeout_ms) * MS + p.cfg.s2r.max_delay_us();
        p.run_until(bound + SEC);
        let at = p.drive_at(bound).map(|d| d.out);
        assert!(
            at.is_some_and(|o| o.twist == Twist::STOP),
            "{ctx}: still {at:?} {} ms after the processor hung\n{}",
            (bound - hang) / MS,
            p.describe(bound - 100 * MS, bound)
        );
        p.assert_safe(&ctx);
    }
}

/// Test 3: Heavy reordering (jitter far above the command interval), duplication
/// and loss on the command path: the rover never applies a command older
/// than one it applied, never an expired one (checked against its
/// `expires_rover_us` on the rover clock), and never holds one past its
/// validity; and the run really exercised reordering, duplicates and expiry.
#[test]
fn commands_apply_in_order_and_never_expired() {
    let (mut refused_older, mut refused_expired, mut applied) = (0, 0, 0);
    for seed in 0..30 {
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = if seed % 2 == 0 { 5 * SEC as i64 } else { -5 * SEC as i64 };
        // 40..360 ms one way against a 300 ms TTL; a late command is nearly
        // always older than one already applied, so spikes of +350 ms for a
        // second make runs of newer commands arrive expired.
        let spikes = (0..3).map(|k| (T0 + (3 * k + 1) * SEC, T0 + (3 * k + 2) * SEC, 350 * MS)).collect();
        cfg.s2r = LinkConfig { latency_us: 40 * MS, jitter_us: 320 * MS, loss: 0.05, duplicate: 0.3, delay_spikes: spikes, ..Default::default() };
        // Frames reordered and duplicated too (loss there would only cost Reed–Solomon decodes).
        cfg.r2s = LinkConfig { latency_us: 20 * MS, jitter_us: 30 * MS, duplicate: 0.2, ..Default::default() };
        cfg.station.max_frame_age_ms = 400;
        let mut p = Pair::new(cfg, clear_path());
        p.run_until(T0 + 10 * SEC);
        let ctx = format!("seed {seed}");
        p.assert_safe(&ctx);

        // The drive's command sequence never goes back within a connection.
        let mut last: Option<(u64, u64)> = None;
        for d in &p.trace.drive {
            let Some(seq) = d.out.command_sequence else { continue };
            let gen = p.trace.commands_rx.iter().rev().find(|c| c.at <= d.at && c.result.is_ok() && c.cmd.sequence == seq).map(|c| c.gen);
            let gen = gen.unwrap_or_else(|| panic!("{ctx}: drive applies unknown command {seq}"));
            if let Some((g, s)) = last.filter(|&(g, _)| g == gen) {
                assert!(seq > s, "{ctx}: gen {g}: drive went from command {s} back to {seq}");
            }
            last = Some((gen, seq));
        }
        assert!(p.s2r.counts.datagrams_duplicated > 0, "{ctx}: nothing duplicated");
        for c in &p.trace.commands_rx {
            match c.result {
                Ok(()) => applied += 1,
                Err(CommandReject::NotNewer { .. }) => refused_older += 1,
                Err(CommandReject::Expired { .. }) => refused_expired += 1,
                _ => {}
            }
        }
    }
    assert!(applied > 1000, "only {applied} commands applied");
    assert!(refused_older > 1000, "reordering barely exercised: {refused_older} older commands refused");
    assert!(refused_expired > 10, "expiry barely exercised: {refused_expired} expired commands refused");
}

/// The recover-hold multiplier that can be in force: `DegradePolicy` doubles
/// it for every failed probe (a step up undone within `recover_hold_ms`), up
/// to `max_recover_backoff`. Counted from the level trace.
fn recover_backoff_bound(p: &Pair) -> u64 {
    let d = &p.cfg.rover.degrade;
    let hold = d.recover_hold_ms * MS;
    let mut levels = vec![(T0, 0)];
    levels.extend(p.trace.levels.iter().copied());
    let failed = levels.windows(3).filter(|w| w[1].1 < w[0].1 && w[2].1 > w[1].1 && w[2].0 - w[1].0 < hold).count();
    (1u64 << failed.min(16)).min(d.max_recover_backoff as u64)
}

/// The bound on coming back to level 0 from `level` once the link is good
/// again: each step up waits `recover_hold_ms` times the backoff in force;
/// plus the settling of the smoothed arrival time (a few reports at the
/// slowest level's rate) and a round trip.
fn recovery_bound_us(p: &Pair, level: usize) -> u64 {
    let d = &p.cfg.rover.degrade;
    let slowest_fps = d.levels.iter().map(|l| l.max_fps).fold(f32::INFINITY, f32::min);
    let settle = (10.0 * SEC as f32 / slowest_fps) as u64 + p.cfg.r2s.max_delay_us() + p.cfg.s2r.max_delay_us();
    level as u64 * d.recover_hold_ms * MS * recover_backoff_bound(p) + settle
}

/// Runs `p` until its level is back to 0 (or the bound); asserts it got there
/// in time, stepping only up on the way.
fn assert_recovers(p: &mut Pair, from: u64, ctx: &str) {
    let level = p.rover().level_index();
    let bound = from + recovery_bound_us(p, level);
    let ok = p.run_until_or(bound, |p| p.rover().level_index() == 0);
    assert!(
        ok,
        "{ctx}: still at level {} {:.1} s after recovery (from level {level}, backoff ≤ {})\n{:?}",
        p.rover().level_index(),
        (bound - from) as f64 / SEC as f64,
        recover_backoff_bound(p),
        p.trace.levels
    );
    let mut prev = level;
    for &(at, l) in p.trace.levels.iter().filter(|l| l.0 > from) {
        assert!(l < prev, "{ctx}: stepped down to {l} at {} on a good link", at - T0);
        prev = l;
    }
}

/// Test 4a: Frames reaching the station later than `late_arrival_ms` after capture
/// (a slow link: 130 ms one way) step the ladder up; once the link is fast
/// again it comes back to level 0 within the bound the hold times and
/// backoff give.
#[test]
fn late_arrivals_degrade_then_recover() {
    for seed in 0..20 {
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = 2 * SEC as i64;
        cfg.r2s = LinkConfig::clean(10, 3);
        cfg.s2r = LinkConfig::clean(10, 3);
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        let slow = T0 + 2 * SEC;
        p.run_until(slow);
        assert_eq!(p.rover().level_index(), 0, "{ctx}: degraded on a good link");
        // Late, but not past the station's max_frame_age_ms: frames are still processed.
        let late = p.cfg.rover.degrade.late_arrival_ms;
        p.link_mut(Dir::RoverToStation).latency_us = (late + 30) * MS;
        // A handful of reports (at 30 fps) is enough for the smoothed arrival time to pass the limit.
        let ok = p.run_until_or(slow + SEC, |p| p.rover().level_index() >= 1);
        assert!(ok, "{ctx}: no step down within 1 s of frames arriving {} ms late\n{}", late + 30, p.describe(slow, slow + SEC));
        p.run_until(slow + 6 * SEC);
        let worst = p.rover().level_index();
        let good = p.now;
        p.link_mut(Dir::RoverToStation).latency_us = 10 * MS;
        assert_recovers(&mut p, good, &format!("{ctx} (from {worst})"));
        p.assert_safe(&ctx);
    }
}

/// Test 4b: Slow sends (the link's bandwidth makes a full frame take a whole frame
/// interval, above `overload_fraction`) step the ladder up; the decimated
/// level fits; with the bandwidth back it recovers to 0 within the bound.
#[test]
fn slow_sends_degrade_then_recover() {
    for seed in 0..20 {
        let cfg = clean_links(seed, 10, 3);
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        let slow = T0 + 2 * SEC;
        p.run_until(slow);
        assert_eq!(p.rover().level_index(), 0, "{ctx}: degraded on a good link");
        let f = p.trace.frames_tx.last().cloned().unwrap_or_else(|| panic!("{ctx}: no frame sent"));
        // Every shard is one datagram of at most 1200 bytes: one interval for the whole frame.
        let wire_bytes = (f.originals + f.recoveries) as u64 * 1200;
        p.link_mut(Dir::RoverToStation).bytes_per_s = Some(wire_bytes * SEC / p.frame_interval_us());
        let ok = p.run_until_or(slow + SEC, |p| p.rover().level_index() >= 1);
        assert!(ok, "{ctx}: sends take a whole interval and the ladder did not move\n{}", p.describe(slow, slow + 300 * MS));
        p.run_until(slow + 5 * SEC);
        let good = p.now;
        p.link_mut(Dir::RoverToStation).bytes_per_s = None;
        assert_recovers(&mut p, good, &ctx);
        p.assert_safe(&ctx);
    }
}

/// Test 4c: A slow processor is not a slow link: the ladder listens to send times
/// and arrival times (`DegradePolicy`), so 200 ms of processing per frame
/// (the station skips frames meanwhile) leaves it at level 0.
#[test]
fn slow_processing_does_not_degrade() {
    for seed in 0..10 {
        let mut cfg = PairConfig::new(seed);
        cfg.processing_us = 200 * MS;
        let mut p = Pair::new(cfg, clear_path());
        p.run_until(T0 + 6 * SEC);
        let ctx = format!("seed {seed}");
        assert!(p.trace.levels.is_empty(), "{ctx}: level moved: {:?}", p.trace.levels);
        assert!(p.trace.skipped.len() > 100, "{ctx}: the station kept up ({} skipped)", p.trace.skipped.len());
        p.assert_safe(&ctx);
    }
}

/// Frames the station rebuilt out of those started as datagrams more than a
/// frame deadline before the end of the run.
fn delivered_fraction(p: &Pair) -> (f64, usize) {
    let cutoff = p.now - p.cfg.rover.frame_deadline_ms * MS;
    let sent: Vec<u64> = p.trace.frames_tx.iter().filter(|f| !f.stream && f.at < cutoff).map(|f| f.seq).collect();
    let got = p.trace.frames_rx.iter().filter(|f| sent.contains(&f.seq)).count();
    (got as f64 / sent.len().max(1) as f64, sent.len())
}

/// Test 5: 5–10 % independent loss on rover→station datagrams: with the default
/// FEC nearly every frame is rebuilt, some thanks to recovery shards, and the
/// recovery is sized for roughly the real loss; without recovery shards
/// (`min_recovery = 0`, `max_recovery_fraction = 0`) a frame needs all its
/// originals, and far fewer make it.
#[test]
fn fec_rebuilds_frames_under_loss() {
    // Fewer seeds than elsewhere: every rebuilt-with-recovery frame costs a
    // Reed–Solomon decode (~1 ms: it evaluates over the whole GF(2^16) field).
    for seed in 0..10 {
        let loss = 0.05 + 0.01 * (seed % 6) as f64;
        let run = |fec: FecParams| {
            let mut cfg = PairConfig::new(seed);
            // Raw depth: a frame of ~33 shards.
            cfg.codecs = vec![CodecId::Raw16];
            cfg.carriage = FrameCarriage { fec, ..FrameCarriage::default() };
            cfg.r2s = LinkConfig { latency_us: 10 * MS, jitter_us: 3 * MS, loss, ..Default::default() };
            cfg.s2r = LinkConfig::clean(10, 3);
            let mut p = Pair::new(cfg, clear_path());
            p.run_until(T0 + 4 * SEC);
            p
        };
        let ctx = format!("seed {seed}, loss {loss:.2}");
        let with = run(FecParams::default());
        let without = run(FecParams { min_recovery: 0, max_recovery_fraction: 0.0, ..FecParams::default() });
        let (got_with, n) = delivered_fraction(&with);
        let (got_without, _) = delivered_fraction(&without);
        let k = with.trace.frames_tx.iter().map(|f| f.originals).max().unwrap_or(0);
        assert!(k >= 20, "{ctx}: frames of only {k} shards");
        assert!(n > 100, "{ctx}: only {n} frames sent");
        assert!(with.fec_stats().frames_recovered > 0, "{ctx}: no frame needed recovery shards: {:?}", with.fec_stats());
        assert!(got_with >= 0.9, "{ctx}: only {:.0} % of frames rebuilt with FEC", got_with * 100.0);
        assert!(without.trace.frames_tx.iter().all(|f| f.recoveries == 0), "{ctx}: recovery shards with FEC off");
        // Without recovery a frame of k shards survives with (1 − loss)^k.
        let expect = (1.0 - loss).powi(k as i32);
        assert!(got_without <= expect + 0.15, "{ctx}: {:.0} % rebuilt without FEC, (1 − p)^k = {:.0} %", got_without * 100.0, expect * 100.0);
        assert!(got_with - got_without >= 0.3, "{ctx}: FEC {got_with:.2} vs none {got_without:.2}");
        // The recovery was sized for the measured loss.
        let sized = with.trace.frames_tx.last().and_then(|f| f.loss).unwrap_or(0.0);
        assert!(sized > loss / 2.0 && sized < loss * 2.0, "{ctx}: recovery sized for loss {sized:.3}");
        with.assert_safe(&ctx);
        without.assert_safe(&ctx);
        // Lost shards never stall the sender: datagram frames are written at once.
        assert!(with.trace.frame_fates.iter().all(|f| f.3 == FrameFate::Written), "{ctx}: frames reset");
    }
}

/// Test 6: A 2 s blackout both ways: the rover stops at the watchdog deadline,
/// gives the connection up after exactly `link_silence_ms` of silence,
/// redials (a fresh handshake and a fresh `StationSession`) and drives again
/// soon after the link returns, never moving in between.
#[test]
fn blackout_stops_redials_and_recovers() {
    for seed in 0..30 {
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = if seed % 2 == 0 { 5 * SEC as i64 } else { -5 * SEC as i64 };
        cfg.r2s = LinkConfig::clean(15, 5);
        cfg.s2r = LinkConfig::clean(15, 5);
        let b0 = T0 + 3 * SEC + seed * 17 * MS;
        let b1 = b0 + 2 * SEC;
        cfg.r2s.blackouts = vec![(b0, b1)];
        cfg.s2r.blackouts = vec![(b0, b1)];
        let mut p = Pair::new(cfg, clear_path());
        let ctx = format!("seed {seed}");
        p.run_until(b0);
        assert!(is_driving(p.drive_at(b0)), "{ctx}: not driving before the blackout");
        let old_gen = p.live_generation().unwrap_or_else(|| panic!("{ctx}: not connected before the blackout"));
        p.run_until(b1 + 3 * SEC);

        let (stop, _) = assert_stopped_at_deadline(&p, b0, &ctx);

        // Link silence: given up at the first instant past link_silence_ms.
        let silent = p.trace.conn.iter().find(|c| c.gen == old_gen && matches!(c.event, ConnEvent::Silent { .. }));
        let silent = silent.unwrap_or_else(|| panic!("{ctx}: link silence never noticed\n{}", p.describe(b0, b1)));
        let ConnEvent::Silent { last_rx_rover_us } = silent.event else { unreachable!() };
        let due = last_rx_rover_us + p.cfg.rover.link_silence_ms * MS + 1;
        // (Polled every SPIN_POLL_US while the session asks to be woken in the past.)
        let spinning = p.trace.spins.iter().any(|s| s.start <= silent.at && silent.at <= s.end + SPIN_POLL_US);
        let slack = if spinning { SPIN_POLL_US } else { 0 };
        assert!(silent.rover_us >= due && silent.rover_us <= due + slack, "{ctx}: silence noticed at rover {}, due at {due}", silent.rover_us);
        assert!(p.rover_to_virtual(last_rx_rover_us) <= b0 + p.cfg.s2r.max_delay_us(), "{ctx}: heard the station during the blackout");

        // Redial: attempts in the blackout go unanswered; one after it connects,
        // at worst after a whole unanswered attempt, the redial delay and four trips.
        let r = &p.cfg.rover;
        let trip = p.cfg.r2s.max_delay_us().max(p.cfg.s2r.max_delay_us());
        let connected = p.trace.conn.iter().find(|c| c.gen > old_gen && matches!(c.event, ConnEvent::Connected(_)));
        let connected = connected.unwrap_or_else(|| panic!("{ctx}: never reconnected\n{}", p.describe(b1 - SEC, b1 + 2 * SEC)));
        assert!(connected.at >= b1, "{ctx}: reconnected during the blackout");
        let by = b1 + (r.dial_answer_ms + r.reconnect_min_ms) * MS + 4 * trip;
        assert!(connected.at <= by, "{ctx}: reconnected {} ms after the blackout\n{}", (connected.at - b1) / MS, p.describe(b1 - SEC, connected.at));
        assert!(p.trace.conn.iter().any(|c| c.gen == connected.gen && c.event == ConnEvent::StationAccepted), "{ctx}: no fresh station session");
        assert!(!p.trace.conn.iter().any(|c| c.event == ConnEvent::HandshakeTimeout), "{ctx}: a handshake timed out");
        assert_eq!(p.rover().state(), RoverLinkState::Connected, "{ctx}");

        // Stopped from the watchdog's stop until it drives again, which it does
        // once a frame went through processing and its command came back.
        let again = p.trace.drive.iter().find(|d| d.at > stop.at && is_driving(Some(d)));
        let again = again.unwrap_or_else(|| panic!("{ctx}: never drove again\n{}", p.describe(connected.at, connected.at + SEC)));
        assert!(again.at > connected.at, "{ctx}: drove before reconnecting");
        assert!(p.trace.drive.iter().filter(|d| d.at > stop.at && d.at < again.at).all(|d| d.out.twist == Twist::STOP), "{ctx}: moved while the link was down");
        let c = &p.cfg;
        let first_command =
            p.frame_interval_us() + c.encode_us + c.processing_us + 2 * (c.r2s.max_delay_us() + c.s2r.max_delay_us()) + c.station.command_interval_ms * MS;
        assert!(again.at <= connected.at + first_command, "{ctx}: drove again only {} ms after reconnecting", (again.at - connected.at) / MS);
        p.assert_safe(&ctx);
    }
}

/// The agent's loop sleeps until `next_wakeup_us`; a session that asks for
/// an instant at or before the one it was just polled at makes it spin.
/// In a run with a watchdog stop on a live link, it must not.
#[test]
fn rover_never_asks_to_be_woken_in_the_past() {
    for seed in 0..10 {
        let mut cfg = PairConfig::new(seed);
        let b0 = T0 + 2 * SEC;
        cfg.s2r.blackouts = vec![(b0, b0 + 600 * MS)];
        let mut p = Pair::new(cfg, clear_path());
        p.run_until(b0 + 2 * SEC);
        let spins: Vec<_> = p.trace.spins.iter().filter(|s| s.side == "rover").collect();
        assert!(spins.is_empty(), "seed {seed}: rover spun: {:?}\n{}", spins, p.describe(b0 + 200 * MS, b0 + 300 * MS));
    }
}

/// A frame still unwritten at `frame_deadline_ms` is reset at the first
/// instant `poll_frame_deadline` allows, by a timer, without the loop spinning.
#[test]
fn frame_deadline_is_a_timer_not_a_spin() {
    for seed in 0..10 {
        let mut cfg = PairConfig::new(seed);
        // 30 kB/s: a 13 kB frame takes ~440 ms, past the 250 ms deadline.
        cfg.r2s.bytes_per_s = Some(30_000);
        let mut p = Pair::new(cfg, clear_path());
        p.run_until(T0 + 2 * SEC);
        let resets: Vec<_> = p.trace.frame_fates.iter().filter(|f| f.3 == FrameFate::Reset).collect();
        assert!(!resets.is_empty(), "seed {seed}: no frame reset");
        for r in resets {
            let started = p.trace.frames_tx.iter().find(|f| f.gen == r.1 && f.seq == r.2).map(|f| f.at).unwrap_or(0);
            assert_eq!(r.0, started + p.cfg.rover.frame_deadline_ms * MS + 1, "seed {seed}: frame {} reset late; spins {:?}", r.2, p.trace.spins);
        }
        assert!(p.trace.spins.is_empty(), "seed {seed}: spins {:?}", p.trace.spins);
    }
}

/// The harness is deterministic: the same seed gives the same trace, loss,
/// jitter, duplication, blackouts and all; another seed gives another one.
#[test]
fn same_seed_same_run() {
    let run = |seed| {
        let mut cfg = PairConfig::new(seed);
        cfg.rover_clock_offset_us = -5 * SEC as i64;
        cfg.r2s = LinkConfig { latency_us: 15 * MS, jitter_us: 20 * MS, loss: 0.03, duplicate: 0.1, ..Default::default() };
        cfg.s2r =
            LinkConfig { latency_us: 15 * MS, jitter_us: 40 * MS, loss: 0.05, duplicate: 0.2, blackouts: vec![(T0 + SEC, T0 + 2 * SEC)], ..Default::default() };
        let mut p = Pair::new(cfg, clear_path());
        p.run_until(T0 + 4 * SEC);
        let t = &p.trace;
        format!("{:?}{:?}{:?}{:?}{:?}{:?}", t.drive, t.commands_rx, t.frames_tx, t.frames_rx, t.conn, t.levels)
    };
    let a = run(7);
    assert_eq!(a, run(7), "seed 7 ran differently twice");
    assert_ne!(a, run(8), "seeds 7 and 8 ran the same");
}
