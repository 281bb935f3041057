//! `darf-cli eval kitti DIR`: every ranging method against KITTI labels, side by side.

use std::path::PathBuf;

use anyhow::{Context, Result};
use darf_core::eval::{evaluate_kitti, EvalOptions};
use darf_core::kitti::Dataset;
use darf_core::Pipeline;

use darf_core::args::ModelArgs;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    target: Target,
}

#[derive(Debug, clap::Subcommand)]
enum Target {
    /// A folder in KITTI object layout: image_2/, label_2/, calib/.
    Kitti(KittiArgs),
}

#[derive(Debug, clap::Args)]
struct KittiArgs {
    /// The KITTI-layout folder.
    dir: PathBuf,

    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,

    /// Evaluate only the first N frames.
    #[arg(long, value_name = "N")]
    max_frames: Option<usize>,

    /// No per-frame progress on standard error.
    #[arg(long, short)]
    quiet: bool,

    #[command(flatten)]
    models: ModelArgs,
}

pub fn run(args: Args) -> Result<std::process::ExitCode> {
    let Target::Kitti(args) = args.target;
    let mut config = args.models.config()?;
    // The intrinsics come from each frame's calibration file; the camera section only gives the height.
    let height = args.models.camera_height.or(config.camera.as_ref().map(|c| c.height_m)).unwrap_or(1.65);
    config.camera = None;
    let dataset = Dataset::open(&args.dir)?;
    anyhow::ensure!(!dataset.stems.is_empty(), "{}: no images in image_2/", args.dir.display());
    let mut pipeline = Pipeline::new(&config).context("loading models")?;
    let options = EvalOptions { camera_height_m: height, max_frames: args.max_frames, ..EvalOptions::default() };
    let bar = crate::progress::frames(dataset.stems.len() as u64, args.quiet);
    let (report, _) = evaluate_kitti(&mut pipeline, &dataset, &options, |i, _, stem| {
        bar.set_position(i as u64 + 1);
        bar.set_message(stem.to_owned());
    })?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(std::process::ExitCode::SUCCESS)
}
