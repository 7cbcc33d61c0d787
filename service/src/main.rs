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
