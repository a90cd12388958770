//! The `hilare` command: parses the command line and runs the subcommand
//! (their bodies are in `hilare_daemon::commands`).

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = hilare_daemon::cli::Cli::parse();
    match hilare_daemon::commands::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
