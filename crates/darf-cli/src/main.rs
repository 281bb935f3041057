//! `darf-cli`: depth-aware detection and ranging from the command line.

mod options;
mod run;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;

/// Detect objects and their distances in metres, running the detector only on the near
/// region the depth map shows (DARF).
#[derive(Debug, Parser)]
#[command(name = "darf-cli", version, about)]
struct Cli {
    #[command(flatten)]
    run: run::RunArgs,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .init();
    let cli = Cli::parse();
    match run::run(cli.run) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
