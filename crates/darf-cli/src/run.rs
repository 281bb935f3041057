//! The main job: every frame of an image or a folder of images through the pipeline.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use darf_core::{annotate, input, FrameOutput, FrameResult, Pipeline};

use crate::options::ModelArgs;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// An image, or a folder of images.
    pub input: Option<PathBuf>,

    #[command(flatten)]
    pub models: ModelArgs,

    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,

    /// Write one JSON result per frame to PATH, or to standard output with `-`.
    #[arg(long, value_name = "PATH|-")]
    pub jsonl: Option<String>,

    /// Save annotated images and colourised depth maps here.
    #[arg(long, value_name = "DIR")]
    pub save_dir: Option<PathBuf>,

    /// No per-frame summary on standard error.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(args: RunArgs) -> Result<ExitCode> {
    let config = args.models.config()?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(ExitCode::SUCCESS);
    }
    let Some(input_path) = args.input.as_deref() else {
        bail!("no INPUT given (an image or a folder of images); see --help");
    };
    let files = input::list_images(input_path)?;
    if files.is_empty() {
        bail!("{}: no images (looked for {})", input_path.display(), input::IMAGE_EXTENSIONS.join(", "));
    }
    let mut pipeline = Pipeline::new(&config).context("loading models")?;

    let mut jsonl: Option<Box<dyn Write>> = match args.jsonl.as_deref() {
        None => None,
        Some("-") => Some(Box::new(std::io::stdout().lock())),
        Some(path) => Some(Box::new(BufWriter::new(
            File::create(path).with_context(|| format!("cannot create {path}"))?,
        ))),
    };
    if let Some(dir) = &args.save_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }

    let (mut done, mut failed, mut total_ms) = (0usize, 0usize, 0.0f64);
    for (index, path) in files.iter().enumerate() {
        let source = path.display().to_string();
        let outcome = input::read_image(path)
            .and_then(|frame| Ok((pipeline.process_with_maps(&frame, index as u64, &source)?, frame)));
        match outcome {
            Ok((out, frame)) => {
                done += 1;
                total_ms += out.result.timings_ms.total;
                if let Some(w) = jsonl.as_mut() {
                    writeln!(w, "{}", out.result.to_json_line()).context("writing JSONL")?;
                }
                if let Some(dir) = &args.save_dir {
                    save_images(dir, path, &frame, &out)?;
                }
                if !args.quiet {
                    eprintln!("{}", summary_line(&out.result));
                }
            }
            Err(e) => {
                failed += 1;
                eprintln!("error: {e}");
                if let Some(w) = jsonl.as_mut() {
                    let line = serde_json::json!({"frame": index, "source": source, "error": e.to_string()});
                    writeln!(w, "{line}").context("writing JSONL")?;
                }
            }
        }
    }
    if let Some(w) = jsonl.as_mut() {
        w.flush().context("writing JSONL")?;
    }
    if !args.quiet || failed > 0 {
        let mean = if done > 0 { total_ms / done as f64 } else { 0.0 };
        eprintln!("{done} image(s) processed, {failed} failed, {mean:.1} ms per image");
    }
    Ok(if failed > 0 { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

/// One line per frame for people: objects with distances, ROI share, time.
fn summary_line(result: &FrameResult) -> String {
    let objects: Vec<String> = result
        .detections
        .iter()
        .map(|d| match d.distance_m {
            Some(m) => format!("{} {m:.1} m", d.class),
            None => format!("{} ? m", d.class),
        })
        .collect();
    format!(
        "{}: {} object(s){}{} | ROI {:.0}% | {:.0} ms",
        result.source,
        objects.len(),
        if objects.is_empty() { "" } else { ": " },
        objects.join(", "),
        result.roi.fraction * 100.0,
        result.timings_ms.total
    )
}

fn save_images(dir: &Path, path: &Path, frame: &image::RgbImage, out: &FrameOutput) -> Result<()> {
    let stem = path.file_stem().map_or_else(|| "frame".into(), |s| s.to_string_lossy().into_owned());
    let annotated = annotate::annotate(frame, &out.result);
    let target = dir.join(format!("{stem}.darf.png"));
    annotated.save(&target).with_context(|| format!("cannot write {}", target.display()))?;
    let mut depth = annotate::colourise_depth(&out.depth);
    annotate::draw_roi(&mut depth, &out.roi.boxes);
    let target = dir.join(format!("{stem}.depth.png"));
    depth.save(&target).with_context(|| format!("cannot write {}", target.display()))?;
    Ok(())
}
