//! Every decoder against generated and mutated inputs (3,000 per target, or
//! `FUZZ_ITERATIONS`): no panic, no allocation over the target's bound, every
//! error a clear sentence. The benchmark run (≥ 1 M inputs per target) is the
//! `fuzz-decoders` binary.
//!
//! One test function on purpose: the allocation counter is process-wide, so
//! nothing may run beside it.

use integration_tests::fuzz::{self, CountingAlloc};

#[global_allocator]
static A: CountingAlloc = CountingAlloc::new();

#[test]
fn every_decoder_survives_mutated_inputs() {
    let iterations: u64 = std::env::var("FUZZ_ITERATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(3_000);
    let seed: u64 = std::env::var("FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let targets = fuzz::targets();
    let mut reports = Vec::new();
    for t in &targets {
        reports.push(fuzz::run(t, iterations, seed));
    }
    let table = fuzz::table(&reports);
    println!("{table}");
    let mut failures = Vec::new();
    for (t, r) in targets.iter().zip(&reports) {
        if r.panics > 0 {
            failures.push(format!("{}: {} panics", r.target, r.panics));
        }
        if r.over_bound > 0 {
            failures.push(format!("{}: {} inputs allocated over {}", r.target, r.over_bound, r.bound_formula));
        }
        if r.bad_messages > 0 {
            failures.push(format!("{}: {} unclear error messages", r.target, r.bad_messages));
        }
        // The mutator must reach both sides of each decoder, or the run proves nothing.
        if r.errors == 0 {
            failures.push(format!("{}: no input was rejected", r.target));
        }
        if t.seeds_as_is && r.ok == 0 {
            failures.push(format!("{}: no input was accepted (not even the valid seeds)", r.target));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
