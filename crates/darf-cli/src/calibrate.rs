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
    #[arg(required_unless_present_any = ["collect", "auto"])]
    samples: Option<PathBuf>,

    /// Instead, self-calibrate the camera from a video (or a folder of one camera's images):
    /// its height, horizon, pitch and roll from the objects it sees, written as a `[camera]`
    /// section (default: standard output) to pass with --config.
    #[arg(long, value_name = "INPUT", conflicts_with_all = ["samples", "collect"])]
    auto: Option<String>,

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
    if let Some(input) = &args.auto {
        return auto(&args, input);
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

/// At most this many frames a second of video are looked at: the same objects come back frame
/// after frame, and repeats would only make the fit surer than it is.
const AUTO_FRAMES_PER_S: f64 = 2.0;

fn auto(args: &Args, input: &str) -> Result<std::process::ExitCode> {
    let mut config = args.models.config()?;
    let mut camera = config.camera.clone().unwrap_or_default();
    camera.mode = darf_core::ranging::camera::CameraMode::Auto;
    config.camera = Some(camera);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let timeout = std::time::Duration::from_secs(10);
    let (info, _) = crate::source::open(input, crate::source::Selection { start: 0, every: 1, max: Some(1) }, timeout, stop.clone())?;
    let every = info.fps.map_or(1, |fps| (fps / AUTO_FRAMES_PER_S).round().max(1.0) as u64);
    let (info, items) = crate::source::open(input, crate::source::Selection { start: 0, every, max: Some(600) }, timeout, stop)?;
    let mut pipeline = Pipeline::new(&config).context("loading models")?;
    let bar = crate::progress::frames(info.frames.map_or(0, |n| n.div_ceil(every).min(600)), false);
    for item in items {
        if let crate::source::Item::Frame { index, image, source, focal, .. } = item? {
            if let Some(focal) = focal {
                pipeline.set_focal(focal);
            }
            if let Err(e) = pipeline.process(&image, index, &source) {
                bar.suspend(|| eprintln!("warning: {source}: frame {index} skipped: {e}"));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let Some(estimate) = pipeline.camera_estimate().cloned() else { anyhow::bail!("{input}: no frame could be processed") };
    eprintln!(
        "{} of {} objects: height {:.2} ± {:.2} m, horizon row {:.1} ± {:.1}, pitch {:.2}°, roll {:.2}°, fx {:.0} (from {})",
        estimate.objects,
        estimate.objects_seen,
        estimate.height_m,
        estimate.height_sigma_m,
        estimate.horizon_y,
        estimate.horizon_sigma_px,
        estimate.pitch_deg,
        estimate.roll_deg,
        estimate.fx,
        estimate.fx_source.as_str(),
    );
    if let Some(note) = &estimate.fx_note {
        eprintln!("warning: {input}: the file's focal length was not used: {note}");
    }
    let Some(camera) = estimate.camera() else {
        anyhow::bail!("{input}: the camera could not be calibrated: {}", estimate.reason.as_deref().unwrap_or("no estimate"));
    };
    let toml = format!(
        "# Self-calibrated by `darf-cli calibrate --auto {input}` from {} objects.\n[camera]\nfx = {:.2}\nfy = {:.2}\ncx = {:.2}\ncy = {:.2}\nheight_m = {:.3}\npitch_deg = {:.3}\nroll_deg = {:.3}\n",
        estimate.objects,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        camera.height_m,
        camera.pitch.to_degrees(),
        camera.roll.to_degrees(),
    );
    match &args.output {
        Some(path) => {
            std::fs::write(path, &toml).with_context(|| format!("cannot write {}", path.display()))?;
            eprintln!("camera written to {} (use it with --config {})", path.display(), path.display());
        }
        None => print!("{toml}"),
    }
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
