mod pair;
use pair::*;
use protocol::messages::{CodecId, SteerReason, Twist};
use protocol::session::{JobOutcome, FrameCarriage};
use protocol::frame_fec::FecParams;
fn dec() -> Decide { Box::new(|_| JobOutcome::Decided { twist: Twist { linear_mps: 0.5, angular_radps: 0.1 }, reason: SteerReason::Clear, obstacles: 0 }) }
#[test]
fn probe() {
    // 4a
    let mut cfg = PairConfig::new(3);
    cfg.r2s = LinkConfig::clean(10, 3); cfg.s2r = LinkConfig::clean(10, 3);
    let mut p = Pair::new(cfg, dec());
    p.run_until(T0 + 2 * SEC);
    p.link_mut(Dir::RoverToStation).latency_us = 130 * MS;
    p.run_until(T0 + 8 * SEC);
    p.link_mut(Dir::RoverToStation).latency_us = 10 * MS;
    p.run_until_or(T0 + 120 * SEC, |p| p.rover().level_index() == 0);
    println!("4a levels: {:?}", p.trace.levels.iter().map(|(t, l)| ((t - T0) / MS, l)).collect::<Vec<_>>());
    println!("4a stale skips {}", p.trace.skipped.len());
    // 4b
    let mut cfg = PairConfig::new(3);
    cfg.r2s = LinkConfig::clean(10, 3); cfg.s2r = LinkConfig::clean(10, 3);
    let mut p = Pair::new(cfg, dec());
    p.run_until(T0 + 2 * SEC);
    let f = p.trace.frames_tx.last().cloned().unwrap();
    let bw = (f.originals + f.recoveries) as u64 * 1200 * SEC / p.frame_interval_us();
    p.link_mut(Dir::RoverToStation).bytes_per_s = Some(bw);
    p.run_until(T0 + 7 * SEC);
    p.link_mut(Dir::RoverToStation).bytes_per_s = None;
    p.run_until_or(T0 + 120 * SEC, |p| p.rover().level_index() == 0);
    println!("4b bw {bw} levels: {:?}", p.trace.levels.iter().map(|(t, l)| ((t - T0) / MS, l)).collect::<Vec<_>>());
    println!("4b frames at level1: {:?}", p.trace.frames_tx.iter().filter(|f| f.level == 1).take(2).map(|f| (f.bytes, f.originals, f.recoveries)).collect::<Vec<_>>());
    println!("4b fates {:?}", p.trace.frame_fates.iter().filter(|f| f.3 != FrameFate::Written).count());
    // 5
    for fec in [FecParams::default(), FecParams { min_recovery: 0, max_recovery_fraction: 0.0, ..FecParams::default() }] {
        let mut cfg = PairConfig::new(4);
        cfg.codecs = vec![CodecId::Raw16];
        cfg.carriage = FrameCarriage { fec, ..FrameCarriage::default() };
        cfg.r2s = LinkConfig { latency_us: 10 * MS, jitter_us: 3 * MS, loss: 0.09, ..Default::default() };
        let mut p = Pair::new(cfg, dec());
        p.run_until(T0 + 4 * SEC);
        let n = p.trace.frames_tx.len(); let r = p.trace.frames_rx.len();
        println!("5: sent {n} rx {r} stats {:?} last {:?}", p.fec_stats(), p.trace.frames_tx.last().map(|f| (f.originals, f.recoveries, f.loss)));
        let ok = p.trace.commands_rx.iter().filter(|c| c.result.is_ok()).count();
        println!("   cmds ok {ok}, drive changes {}", p.trace.drive.len());
    }
    // 6
    let mut cfg = PairConfig::new(5);
    cfg.r2s = LinkConfig::clean(15, 5); cfg.s2r = LinkConfig::clean(15, 5);
    let b0 = T0 + 3 * SEC; cfg.r2s.blackouts = vec![(b0, b0 + 2 * SEC)]; cfg.s2r.blackouts = vec![(b0, b0 + 2 * SEC)];
    let mut p = Pair::new(cfg, dec());
    p.run_until(b0 + 5 * SEC);
    let conn: Vec<_> = p.trace.conn.iter().map(|c| ((c.at - T0) / MS, c.gen, c.event.clone())).collect();
    println!("6 conn: {conn:?}");
    println!("6 spins: {:?}", p.trace.spins.iter().map(|s| (s.side, (s.start - T0) / MS, (s.end - T0) / MS, s.polls)).collect::<Vec<_>>());
    println!("{}", p.describe(b0 + 2 * SEC, b0 + 2 * SEC + 300 * MS));
}
