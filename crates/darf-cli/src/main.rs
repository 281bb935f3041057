//! `darf-cli`: depth-aware detection and ranging on images from the command line.

use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Parser;
use darf_core::depth::DepthPreset;
use darf_core::{annotate, input, Config, Pipeline};

/// Detect objects and their distances in metres, running the detector only on the near
/// region the depth map shows (DARF).
#[derive(Debug, Parser)]
#[command(name = "darf-cli", version, about)]
struct Args {
    /// An image, or a folder of images.
    input: Option<PathBuf>,

    /// Directory holding the models.
    #[arg(long, env = "DARF_MODELS", value_name = "DIR")]
    models: Option<PathBuf>,

    /// Depth network preset: midas-small, dpt-hybrid, dpt-large, rtmonodepth.
    #[arg(long, value_name = "PRESET")]
    depth: Option<DepthPreset>,

    /// Depth model file (default: the preset's file in the models directory).
    #[arg(long, value_name = "PATH")]
    depth_model: Option<PathBuf>,

    /// Detector model file (Ultralytics or YOLOX ONNX export).
    #[arg(long, value_name = "PATH")]
    detector: Option<PathBuf>,

    /// Configuration file (TOML); command-line options override it.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,

    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,

    /// Skip DARF: run the detector on the full frame (the baseline).
    #[arg(long)]
    no_darf: bool,

    /// Minimum detection confidence.
    #[arg(long, value_name = "P")]
    conf: Option<f32>,

    /// ONNX Runtime intra-op threads (0: one per core).
    #[arg(long, value_name = "N")]
    threads: Option<usize>,

    /// Write one JSON result per frame to PATH, or to standard output with `-`.
    #[arg(long, value_name = "PATH|-")]
    jsonl: Option<String>,

    /// Save annotated images and colourised depth maps here.
    #[arg(long, value_name = "DIR")]
    save_dir: Option<PathBuf>,

    /// No per-frame summary on standard error.
    #[arg(long, short)]
    quiet: bool,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    match run(Args::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Defaults, then the config file, then `DARF_MODELS`/`--models` and the other options.
fn effective_config(args: &Args) -> Result<Config> {
    let mut config = match &args.config {
        Some(path) => Config::from_file(path)?,
        None => Config::default(),
    };
    if let Some(dir) = &args.models {
        config.models_dir = dir.clone();
    }
    if let Some(preset) = args.depth {
        config.depth.preset = preset;
        config.depth.model = None;
    }
    if let Some(path) = &args.depth_model {
        config.depth.model = Some(path.clone());
    }
    if let Some(path) = &args.detector {
        config.detector.model = path.clone();
    }
    if args.no_darf {
        config.darf.enabled = false;
    }
    if let Some(conf) = args.conf {
        config.detector.confidence = conf;
    }
    if let Some(threads) = args.threads {
        config.runtime.intra_threads = threads;
    }
    config.validate()?;
    Ok(config)
}

fn run(args: Args) -> Result<ExitCode> {
    let config = effective_config(&args)?;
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

fn summary_line(result: &darf_core::FrameResult) -> String {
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

fn save_images(dir: &Path, path: &Path, frame: &image::RgbImage, out: &darf_core::FrameOutput) -> Result<()> {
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
