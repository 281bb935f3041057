//! `darf-cli calibrate`: fit the five distance models to samples and write a calibration file,
//! or `--collect` samples from labelled frames.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use darf_core::ranging::calibrate::{calibrate, read_samples, write_samples, Sample};
use darf_core::eval::{evaluate_kitti, EvalOptions};
use darf_core::eval::kitti::Dataset;
use darf_core::Pipeline;

use darf_core::args::ModelArgs;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Samples CSV with columns relative_depth,distance_m (optional: class).
    #[arg(required_unless_present = "collect")]
    samples: Option<PathBuf>,

    /// Instead of fitting, write samples from a KITTI-layout folder (image_2/, label_2/, calib/):
    /// the pipeline's detections matched to labels, with the labels' distances.
    #[arg(long, value_name = "DIR", conflicts_with = "samples")]
    collect: Option<PathBuf>,

    /// The calibration file to write (default: beside SAMPLES, `.calibration.toml`); with
    /// --collect, the CSV (default: standard output).
    #[arg(long, short, value_name = "FILE")]
    output: Option<PathBuf>,

    /// With --collect: only objects up to this many metres away.
    #[arg(long, value_name = "M")]
    max_distance: Option<f64>,

    #[command(flatten)]
    models: ModelArgs,
}

pub fn run(args: Args) -> Result<std::process::ExitCode> {
    if let Some(dir) = &args.collect {
        return collect(&args, dir);
    }
    let Some(path) = &args.samples else { anyhow::bail!("give a samples CSV or --collect DIR") };
    let samples = read_samples(path)?;
    let report = calibrate(&samples, path)?;
    print!("{}", report.table());
    let target = args.output.clone().unwrap_or_else(|| path.with_extension("calibration.toml"));
    let calibration = report.calibration();
    std::fs::write(&target, calibration.to_toml()).with_context(|| format!("cannot write {}", target.display()))?;
    eprintln!(
        "best: {} ({:.2} % average error); calibration written to {} (use it with --calibration {})",
        calibration.model.as_str(),
        report.models[report.best].average_error_pct,
        target.display(),
        target.display()
    );
    Ok(std::process::ExitCode::SUCCESS)
}

fn collect(args: &Args, dir: &std::path::Path) -> Result<std::process::ExitCode> {
    let mut config = args.models.config()?;
    let height = args.models.camera_height.unwrap_or(1.65);
    config.camera = None;
    let dataset = Dataset::open(dir)?;
    let mut pipeline = Pipeline::new(&config).context("loading models")?;
    let options = EvalOptions { camera_height_m: height, ..EvalOptions::default() };
    let bar = crate::progress::frames(dataset.stems.len() as u64, false);
    let (_, objects) = evaluate_kitti(&mut pipeline, &dataset, &options, |i, _, stem| {
        bar.set_position(i as u64 + 1);
        bar.set_message(stem.to_owned());
    })?;
    bar.finish_and_clear();
    let samples: Vec<Sample> = objects
        .into_iter()
        .filter(|o| o.relative_depth.is_finite() && args.max_distance.is_none_or(|m| o.z <= m))
        .map(|o| Sample { relative_depth: o.relative_depth, distance_m: o.z, class: Some(o.class), line: 0 })
        .collect();
    let n = samples.len();
    match &args.output {
        Some(path) => {
            let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
            write_samples(std::io::BufWriter::new(file), &samples).with_context(|| format!("writing {}", path.display()))?;
            eprintln!("{n} samples written to {}", path.display());
        }
        None => {
            let mut out = std::io::stdout().lock();
            write_samples(&mut out, &samples).context("writing samples")?;
            out.flush()?;
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}
