//! `darf-cli`: depth-aware detection and ranging from the command line.

mod bench;
mod calibrate;
mod eval;
mod progress;
mod run;
mod source;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::Layer;

/// Detect objects and their distances in metres, running the detector only on the near
/// region the depth map shows (DARF).
#[derive(Debug, Parser)]
#[command(name = "darf-cli", version, about, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: run::RunArgs,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Fit the five distance models to samples (or collect samples from labelled frames).
    Calibrate(calibrate::Args),
    /// Measure distance accuracy against ground truth.
    Eval(eval::Args),
    /// Time DARF against the full-frame detector and the pipeline without DARF, side by side.
    Bench(bench::Args),
}

fn main() -> ExitCode {
    // Log lines go through the progress bar's writer, so they never cut across the bar.
    let indicatif = tracing_indicatif::IndicatifLayer::new();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into());
    tracing_subscriber::registry()
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(indicatif.get_stderr_writer())
                .with_ansi(std::io::stderr().is_terminal())
                .with_filter(filter),
        )
        .with(indicatif)
        .init();
    let cli = Cli::parse();
    let outcome = match cli.command {
        Some(Command::Calibrate(args)) => calibrate::run(args),
        Some(Command::Eval(args)) => eval::run(args),
        Some(Command::Bench(args)) => bench::run(args),
        None => run::run(cli.run),
    };
    match outcome {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
