//! `ground-station`: runs the detection pipeline and serves rovers over QUIC.
//! The subcommands (`cli/`) belong to this binary; the library returns its own errors.

use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser, Debug)]
#[command(name = "ground-station", version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("GIT_REV"), ")"), about = "Obstacle detection and steering for rovers, over QUIC")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the detection pipeline on a PCD file and print what it found.
    Detect(cli::detect::Args),
    /// Score ground and obstacle detection against the simulator's ground truth, per world and method.
    Eval(cli::eval::Args),
    /// Serve rovers: receive clouds, detect obstacles, send steering commands.
    Serve(cli::serve::Args),
    /// Create the station's CA and issue rover certificates.
    Pair(cli::pair::Args),
    /// Run the pipeline, tracker and planner over a capture file: JSON lines, the dashboard, MCAP.
    Replay(cli::replay::Args),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions { shell: clap_complete::Shell },
    /// Print the man page (roff) of this program and its subcommands.
    Man,
}

fn main() -> std::process::ExitCode {
    let args = Cli::parse();
    // `detect` writes its files (--write-clusters) before it prints.
    if matches!(args.command, Command::Detect(_) | Command::Completions { .. } | Command::Man) {
        link_io::stdout_pipe::end_quietly_when_stdout_closes();
    }
    let result = match args.command {
        Command::Detect(a) => cli::detect::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Serve(a) => cli::serve::run(a),
        Command::Pair(a) => cli::pair::run(a),
        Command::Replay(a) => cli::replay::run(a),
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
