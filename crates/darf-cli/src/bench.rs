//! `darf-cli bench INPUT`: the thesis's speed comparisons, measured side by side.
//!
//! For every frame and run, interleaved so that drift of the machine hits all of them alike:
//! the DARF pipeline (depth + filter + ROI detection + ranging), the same pipeline without DARF
//! (depth + full-frame detection + ranging), and the full-frame detector alone. Detection times
//! on the full frame and on the ROI come from inside the two pipeline runs.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{ensure, Context, Result};
use darf_core::args::ModelArgs;
use darf_core::roi::detect_full;
use darf_core::{FrameOptions, Pipeline};
use image::RgbImage;
use serde::Serialize;

use crate::source::{self, Item, Selection};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// An image, a folder of images, or a video.
    input: String,

    /// Timed runs per frame (after one untimed warm-up pass over the first frame).
    #[arg(long, default_value_t = 3, value_name = "N")]
    runs: usize,

    /// Use at most N frames of the input.
    #[arg(long, default_value_t = 50, value_name = "N")]
    max_frames: u64,

    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,

    #[command(flatten)]
    models: ModelArgs,
}

/// Medians in milliseconds over every frame × run, and the ratios the thesis reports.
#[derive(Debug, Serialize)]
struct Report {
    frames: usize,
    runs: usize,
    /// Mean fraction of the frame the DARF ROI covers.
    roi_fraction: f64,
    /// (a) Detection on the full frame, inside the pipeline without DARF.
    detect_full_ms: f64,
    /// (b) Detection on the ROI, inside the DARF pipeline.
    detect_roi_ms: f64,
    /// b / a.
    detect_ratio: f64,
    /// The thesis's form of `detect_ratio`: (1 − b/a) × 100.
    detect_less_time_pct: f64,
    /// (c) The whole DARF pipeline: depth + filter + ROI detection + ranging.
    pipeline_ms: f64,
    /// (d) The full-frame detector alone.
    yolo_full_ms: f64,
    /// c / d, the thesis's ≈ 1.5.
    pipeline_ratio: f64,
    /// (e) The pipeline without DARF: depth + full-frame detection + ranging.
    nodarf_ms: f64,
    /// c / e: below 1, DARF pays for itself.
    darf_gain: f64,
    /// The depth net's share of the pipeline, and the filter and ranging (medians in the DARF run).
    depth_ms: f64,
    darf_ms: f64,
    ranging_ms: f64,
    /// depth_ms / yolo_full_ms: how much of `pipeline_ratio` the depth net alone accounts for.
    depth_ratio: f64,
    /// Video only: the schedule the frames ran under in order (`[schedule] mode`)…
    #[serde(skip_serializing_if = "Option::is_none")]
    schedule: Option<&'static str>,
    /// …the mean wall time of the scheduled pipeline per frame (every stage, tracking included)…
    #[serde(skip_serializing_if = "Option::is_none")]
    scheduled_ms_per_frame: Option<f64>,
    /// …the mean of the full-frame detector alone (d), timed on the same frames…
    #[serde(skip_serializing_if = "Option::is_none")]
    detector_ms_per_frame: Option<f64>,
    /// …and their ratio: below 1, distances, speeds and TTC cost less than plain detection.
    #[serde(skip_serializing_if = "Option::is_none")]
    cost_ratio: Option<f64>,
    /// The scheduled depth pass's mean cost per frame over the detector's.
    #[serde(skip_serializing_if = "Option::is_none")]
    scheduled_depth_ratio: Option<f64>,
    /// ONNX Runtime intra-op threads per session (0: its default, one per physical core).
    threads: usize,
    cores: usize,
    cpu: String,
    depth_model: String,
    detector: String,
}

pub fn run(args: Args) -> Result<std::process::ExitCode> {
    ensure!(args.runs > 0, "--runs must be at least 1");
    let config = args.models.config()?;
    let (frames, fps) = read_frames(&args.input, args.max_frames)?;
    let mut pipeline = Pipeline::new(&config).context("loading models")?;
    let depth_model = config.depth_model_path().display().to_string();
    let detector = config.detector_model_path().display().to_string();

    let with_darf = FrameOptions { darf: Some(true), ..FrameOptions::default() };
    let without = FrameOptions { darf: Some(false), ..FrameOptions::default() };
    let thresholds = config.detector.thresholds();
    let imgsz = config.detector.imgsz;
    let ms = |d: Duration| d.as_secs_f64() * 1e3;

    // Warm-up: a session's first runs are its set-up, not its cost.
    if let Some((source, frame, _)) = frames.first() {
        for _ in 0..darf_core::runtime::WARM_UP_RUNS {
            pipeline.process_with(frame, 0, source, &with_darf)?;
            pipeline.process_with(frame, 0, source, &without)?;
        }
    }

    let mut s = Samples::default();
    let mut roi_sum = 0.0;
    let video = fps.is_some();
    let mut schedule = pipeline.scheduler();
    let (mut scheduled_sum, mut scheduled_depth_sum, mut detector_sum) = (0.0, 0.0, 0.0);
    let bar = crate::progress::frames((frames.len() * args.runs) as u64, args.json);
    for run in 0..args.runs {
        schedule.reset();
        for (i, (source, frame, t)) in frames.iter().enumerate() {
            // Alternate the order so neither pipeline always runs on a warmer cache.
            let darf_first = (run + i) % 2 == 0;
            let mut time_pipeline = |options: &FrameOptions| -> Result<_> {
                let start = Instant::now();
                let out = pipeline.process_with(frame, i as u64, source, options)?;
                Ok((ms(start.elapsed()), out.result))
            };
            let ((c, darf), (e, nodarf)) = if darf_first {
                let c = time_pipeline(&with_darf)?;
                (c, time_pipeline(&without)?)
            } else {
                let e = time_pipeline(&without)?;
                (time_pipeline(&with_darf)?, e)
            };
            if video {
                // The frames in order under the schedule, beside the same frame's other runs.
                let start = Instant::now();
                let out = pipeline.process_scheduled(frame, i as u64, *t, source, &FrameOptions::default(), &mut schedule)?;
                scheduled_sum += ms(start.elapsed());
                scheduled_depth_sum += out.result.timings_ms.depth;
            }
            let start = Instant::now();
            detect_full(pipeline.detector(), frame, imgsz, &thresholds)?;
            let d = ms(start.elapsed());
            detector_sum += d;

            s.detect_full.push(nodarf.timings_ms.detect);
            s.detect_roi.push(darf.timings_ms.detect);
            s.pipeline.push(c);
            s.yolo.push(d);
            s.nodarf.push(e);
            s.depth.push(darf.timings_ms.depth);
            s.darf.push(darf.timings_ms.darf);
            s.ranging.push(darf.timings_ms.ranging);
            if run == 0 {
                roi_sum += darf.roi.fraction as f64;
            }
            bar.inc(1);
        }
    }
    bar.finish_and_clear();

    let (a, b) = (median(&mut s.detect_full), median(&mut s.detect_roi));
    let (c, d, e) = (median(&mut s.pipeline), median(&mut s.yolo), median(&mut s.nodarf));
    let depth_ms = median(&mut s.depth);
    let n = (frames.len() * args.runs) as f64;
    let (scheduled, detector_mean) = (scheduled_sum / n, detector_sum / n);
    let report = Report {
        frames: frames.len(),
        runs: args.runs,
        roi_fraction: roi_sum / frames.len() as f64,
        detect_full_ms: a,
        detect_roi_ms: b,
        detect_ratio: b / a,
        detect_less_time_pct: (1.0 - b / a) * 100.0,
        pipeline_ms: c,
        yolo_full_ms: d,
        pipeline_ratio: c / d,
        nodarf_ms: e,
        darf_gain: c / e,
        depth_ms,
        darf_ms: median(&mut s.darf),
        ranging_ms: median(&mut s.ranging),
        depth_ratio: depth_ms / d,
        schedule: video.then(|| schedule.mode().as_str()),
        scheduled_ms_per_frame: video.then_some(scheduled),
        detector_ms_per_frame: video.then_some(detector_mean),
        cost_ratio: video.then_some(scheduled / detector_mean),
        scheduled_depth_ratio: video.then_some(scheduled_depth_sum / n / detector_mean),
        threads: config.runtime.intra_threads,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        cpu: cpu_model(),
        depth_model,
        detector,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
    }
    Ok(std::process::ExitCode::SUCCESS)
}

#[derive(Default)]
struct Samples {
    detect_full: Vec<f64>,
    detect_roi: Vec<f64>,
    pipeline: Vec<f64>,
    yolo: Vec<f64>,
    nodarf: Vec<f64>,
    depth: Vec<f64>,
    darf: Vec<f64>,
    ranging: Vec<f64>,
}

/// Decoded frames: name, image, time in seconds.
type Frames = Vec<(String, RgbImage, f64)>;

/// Decodes the frames up front, so decoding is outside every timing; the frame rate for a video.
fn read_frames(input: &str, max: u64) -> Result<(Frames, Option<f64>)> {
    let selection = Selection { start: 0, every: 1, max: Some(max) };
    let (info, items) = source::open(input, selection, Duration::from_secs(30), Arc::new(AtomicBool::new(false)))?;
    let frame_s = 1.0 / info.fps.unwrap_or(1.0);
    let mut frames = Vec::new();
    for item in items {
        match item? {
            Item::Frame { source, image, index, timestamp_ms, .. } => {
                // A video's frames share its name; tell them apart by index.
                let name = if source == input { format!("{source}#{index}") } else { source };
                frames.push((name, image, timestamp_ms.map_or(index as f64 * frame_s, |ms| ms / 1e3)));
            }
            Item::Failed(f) => tracing::warn!(frame = f.index, source = %f.source, "skipped: {}", f.error),
        }
    }
    ensure!(!frames.is_empty(), "{input}: no frame could be read");
    Ok((frames, info.is_video.then(|| info.fps.unwrap_or(25.0))))
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned())
}

fn table(r: &Report) -> String {
    let threads = if r.threads == 0 { "ONNX Runtime's default".to_owned() } else { r.threads.to_string() };
    format!(
        "{frames} frames × {runs} runs; {cpu}, {cores} cores, intra-op threads: {threads}\n\
         mean ROI fraction        {roi:.3}\n\
         \n\
         stage (median ms)\n\
         (a) detect, full frame   {a:8.2}\n\
         (b) detect, DARF ROI     {b:8.2}\n\
         (c) DARF pipeline        {c:8.2}   (depth {depth:.2}, filter {darf:.2}, ranging {ranging:.2})\n\
         (d) detector alone       {d:8.2}\n\
         (e) pipeline, no DARF    {e:8.2}\n\
         \n\
         detect_ratio   b/a = {dr:.3}   ({less:.1} % less time; thesis: 85.22 %)\n\
         pipeline_ratio c/d = {pr:.3}   (thesis: ≈ 1.5; the depth net alone is {depthr:.2}× the detector)\n\
         darf_gain      c/e = {dg:.3}\n{scheduled}",
        frames = r.frames,
        runs = r.runs,
        cpu = r.cpu,
        cores = r.cores,
        roi = r.roi_fraction,
        a = r.detect_full_ms,
        b = r.detect_roi_ms,
        c = r.pipeline_ms,
        depth = r.depth_ms,
        darf = r.darf_ms,
        ranging = r.ranging_ms,
        d = r.yolo_full_ms,
        e = r.nodarf_ms,
        dr = r.detect_ratio,
        less = r.detect_less_time_pct,
        pr = r.pipeline_ratio,
        depthr = r.depth_ratio,
        dg = r.darf_gain,
        scheduled = match (r.schedule, r.scheduled_ms_per_frame, r.detector_ms_per_frame, r.cost_ratio) {
            (Some(mode), Some(sched), Some(det), Some(ratio)) => format!(
                "\nvideo, frames in order under the {mode} schedule (means)\n\
                 scheduled pipeline       {sched:8.2}\n\
                 detector alone           {det:8.2}\n\
                 cost_ratio = {ratio:.3}   (depth {:.2}× the detector per frame)\n",
                r.scheduled_depth_ratio.unwrap_or(f64::NAN)
            ),
            _ => String::new(),
        },
    )
}
