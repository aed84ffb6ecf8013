//! Fuzz benchmark of every decoder: `fuzz-decoders [--iterations N] [--seed S]
//! [--target NAME ...] [--json]`. Runs each target (see
//! `integration_tests::fuzz::targets`) for N generated or mutated inputs
//! (default 1,000,000), one after another on one thread, and prints a table:
//! inputs, accepted, errors, panics, allocations over the target's bound, unclear
//! error messages, the largest allocation peak, and time per input. Exits 1 if
//! any target panicked, allocated over its bound or printed an unclear error.
//!
//! `--replay HEX --target NAME [--dims W,H]` decodes one input (a sample from a
//! report) and prints its errors, allocation peak and bound; `--list` lists targets.
//!
//! `cargo build --release -p integration-tests --bin fuzz-decoders && target/release/fuzz-decoders`

use clap::Parser;
use integration_tests::fuzz::{self, CountingAlloc};

#[global_allocator]
static A: CountingAlloc = CountingAlloc::new();

#[derive(Parser)]
#[command(about = "Fuzz every decoder with generated and mutated inputs")]
struct Args {
    /// Inputs per target.
    #[arg(long, default_value_t = 1_000_000)]
    iterations: u64,
    /// Mutator seed (the run is deterministic for a seed).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Only these targets (repeatable); default all.
    #[arg(long = "target")]
    targets: Vec<String>,
    /// Print the reports as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// List the targets and exit.
    #[arg(long)]
    list: bool,
    /// Decode this one input (hex) with the one --target given, print what happened.
    #[arg(long, value_name = "HEX")]
    replay: Option<String>,
    /// Image size W,H for --replay of a depth target (default: the target's first seed, 32,24).
    #[arg(long, value_name = "W,H")]
    dims: Option<String>,
}

fn main() {
    let args = Args::parse();
    let all = fuzz::targets();
    if args.list {
        for t in &all {
            println!("{:<15} {}  [bound {}]", t.name, t.about, t.bound_formula);
        }
        return;
    }
    for name in &args.targets {
        if !all.iter().any(|t| t.name == name) {
            let names: Vec<&str> = all.iter().map(|t| t.name).collect();
            eprintln!("fuzz-decoders: unknown target {name:?} (targets: {})", names.join(", "));
            std::process::exit(2);
        }
    }
    if let Some(hex) = &args.replay {
        let [name] = args.targets.as_slice() else {
            eprintln!("fuzz-decoders: --replay needs exactly one --target");
            std::process::exit(2);
        };
        let t = all.iter().find(|t| &t.name == name).unwrap();
        let input = fuzz::from_hex(hex).unwrap_or_else(|e| {
            eprintln!("fuzz-decoders: --replay: {e}");
            std::process::exit(2)
        });
        let dims = args.dims.as_deref().map(|d| {
            let p: Vec<u32> = d.split(',').filter_map(|x| x.trim().parse().ok()).collect();
            match p.as_slice() {
                [w, h] => (*w, *h),
                _ => {
                    eprintln!("fuzz-decoders: --dims wants W,H");
                    std::process::exit(2)
                }
            }
        });
        let (out, peak, bound) = fuzz::replay(t, &input, dims);
        println!("target {} input {} bytes: {}", t.name, input.len(), if out.ok { "accepted" } else { "rejected" });
        for e in &out.errors {
            println!("  error: {e}");
            if let Some(p) = fuzz::message_problem(e) {
                println!("    UNCLEAR: {p}");
            }
        }
        println!("  allocation peak {peak} bytes, bound {bound} ({}, claim {})", t.bound_formula, out.claim);
        std::process::exit(if peak > bound || out.errors.iter().any(|e| fuzz::message_problem(e).is_some()) { 1 } else { 0 });
    }
    let mut reports = Vec::new();
    for t in all.iter().filter(|t| args.targets.is_empty() || args.targets.iter().any(|n| n == t.name)) {
        let r = fuzz::run(t, args.iterations, args.seed);
        if !args.json {
            eprintln!(
                "{}: {} inputs in {:.1} s, {} ok, {} errors, {} panics, {} over bound, {} bad messages",
                r.target, r.inputs, r.total_s, r.ok, r.errors, r.panics, r.over_bound, r.bad_messages
            );
        }
        reports.push(r);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports).expect("reports serialise"));
    } else {
        print!("{}", fuzz::table(&reports));
    }
    if !reports.iter().all(|r| r.clean()) {
        std::process::exit(1);
    }
}
