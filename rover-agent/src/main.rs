//! `rover-agent`: captures depth on the rover, streams it to the station, drives.

use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser, Debug)]
#[command(name = "rover-agent", version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("GIT_REV"), ")"), about = "Depth capture, streaming and driving on the rover")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Connect to the station, stream frames and drive on its commands.
    Run(rover_agent::runner::RunOptions),
    /// Record frames from a source into a crash-safe capture file.
    Record(cli::record::Args),
    /// Summarise a capture file.
    Info(cli::info::Args),
    /// Measure a depth codec on a PCD frame.
    Codec(cli::codec::Args),
    /// Turn a capture file into 16-bit depth PNGs, PCD or PLY clouds.
    Export(cli::export::Args),
    /// Fit the camera's height, pitch and roll from frames of flat floor.
    CalibrateMount(cli::calibrate_mount::Args),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions { shell: clap_complete::Shell },
    /// Print the man page (roff) of this program and its subcommands.
    Man,
}

fn main() -> std::process::ExitCode {
    let args = Cli::parse();
    if matches!(args.command, Command::Info(_) | Command::Codec(_) | Command::Completions { .. } | Command::Man) {
        link_io::stdout_pipe::end_quietly_when_stdout_closes();
    }
    let result = match args.command {
        Command::Run(a) => cli::run::run(a),
        Command::Record(a) => cli::record::run(a),
        Command::Info(a) => cli::info::run(a),
        Command::Codec(a) => cli::codec::run(a),
        Command::Export(a) => cli::export::run(a),
        Command::CalibrateMount(a) => cli::calibrate_mount::run(a),
        Command::Completions { shell } => link_io::cli_docs::completions::<Cli>(shell),
        Command::Man => link_io::cli_docs::man::<Cli>(),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
