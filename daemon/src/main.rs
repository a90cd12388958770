//! The `hilare` command (its subcommands are in `hilare_daemon::commands`).

fn main() -> std::process::ExitCode {
    hilare_daemon::commands::main()
}
