//! `didsee`: the daemon and its command-line clients.

mod cli;
mod daemon;
mod tuning;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    tuning::reexec_tuned();
    let args = cli::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("DIDSEE_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in log files and journals.
        .with_ansi(
            std::io::IsTerminal::is_terminal(&std::io::stderr())
                && std::env::var_os("NO_COLOR").is_none(),
        )
        .init();
    // iceoryx2 logs its own failures at warn level; ours say what they mean.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("didsee: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
