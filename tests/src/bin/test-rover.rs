//! The rover agent as a process for the signal, panic and stop-latency tests:
//! exactly `rover-agent run` (the same `rover_agent::runner`, with its
//! signal handlers and panic hook), plus one fault to inject for tests.
//! Usage: `test-rover [rover-agent run options]`.
//!
//! `TEST_ROVER_PANIC_WHEN=PATH` panics a plain thread as soon as PATH exists
//! (the test creates it once the rover drives): a bug outside the drive
//! path, which the panic hook must turn into a stop.

use clap::Parser;

#[derive(Parser, Debug)]
#[command(name = "test-rover")]
struct Cli {
    #[command(flatten)]
    run: rover_agent::runner::RunOptions,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if let Some(trigger) = std::env::var_os("TEST_ROVER_PANIC_WHEN").map(std::path::PathBuf::from) {
        std::thread::spawn(move || {
            while !trigger.exists() {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            panic!("test-rover: injected panic ({} appeared)", trigger.display());
        });
    }
    link_io::logging::init(cli.run.log_format);
    let result = rover_agent::runner::prepare(&cli.run).and_then(|p| {
        if cli.run.check_config {
            println!("{}", p.check_report(&cli.run.config));
            return Ok(());
        }
        rover_agent::runner::run(p).map(|_| ())
    });
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
