//! The main job: every selected frame of an image, a folder or a video through the pipeline,
//! into any combination of outputs.
//!
//! Frames flow through four stages — read/decode, depth, DARF + detection + ranging, outputs —
//! on their own threads, joined by bounded queues, so decoding, both networks and encoding
//! overlap; each stage keeps frame order, so results come out in frame order.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use darf_core::sink::{FailedFrame, FrameSink, ImageDirSink, JsonlSink, McapSink};
use darf_core::output::DetectPass;
use darf_core::schedule::{ScheduleMode, Scheduler};
use darf_core::{DepthStage, DetectStage, FrameDepth, FrameOptions, FrameOutput, FrameResult, Pipeline, ScheduledDepth, StreamPipeline};
use image::RgbImage;
use indicatif::ProgressStyle;
use tracing_indicatif::span_ext::IndicatifSpanExt;

use darf_core::args::ModelArgs;
use darf_core::ranging::focal::FocalReading;
use crate::source::{self, Item, Selection, SourceInfo};

/// Frames waiting between two stages: enough to absorb jitter, few enough to bound memory.
const QUEUE: usize = 2;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// An image, a folder of images, a video file, or a stream URL (rtsp://, http://).
    pub input: Option<String>,

    #[command(flatten)]
    pub models: ModelArgs,

    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,

    /// Write one JSON result per frame to PATH, or to standard output with `-`.
    #[arg(long, value_name = "PATH|-")]
    pub jsonl: Option<String>,

    /// Record an MCAP file (camera image, annotations, depth, results) that Foxglove opens.
    #[arg(long, value_name = "PATH")]
    pub mcap: Option<PathBuf>,

    /// Write an annotated H.264 MP4 at the source's frame rate.
    #[arg(long, value_name = "PATH")]
    pub out_video: Option<PathBuf>,

    /// Save annotated images and colourised depth maps here.
    #[arg(long, value_name = "DIR")]
    pub save_dir: Option<PathBuf>,

    /// Process every Nth frame.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub every: u64,

    /// Skip the frames before this index.
    #[arg(long, value_name = "INDEX", default_value_t = 0)]
    pub start: u64,

    /// Stop after this many processed frames.
    #[arg(long, value_name = "N")]
    pub max_frames: Option<u64>,

    /// Give up on a stream that cannot be opened or stops sending for this many seconds.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    pub timeout: f64,

    /// Run all stages on one thread, one frame at a time (for comparison).
    #[arg(long)]
    pub serial: bool,

    /// On video under the adaptive schedule, run the depth net on its own thread beside the
    /// frames (`schedule.depth_async`): no frame waits for a depth pass, and each map comes in
    /// a frame or so after its picture.
    #[arg(long, conflicts_with = "serial")]
    pub depth_async: bool,

    /// No progress bar or per-frame lines on standard error.
    #[arg(long, short)]
    pub quiet: bool,
}

/// A frame after the last pipeline stage.
struct Done {
    index: u64,
    timestamp_ms: Option<f64>,
    source: String,
    decode_ms: f64,
    outcome: std::result::Result<(RgbImage, FrameOutput), String>,
}

impl Done {
    fn failed(f: FailedFrame, decode_ms: f64) -> Self {
        Done { index: f.index, timestamp_ms: f.timestamp_ms, source: f.source, decode_ms, outcome: Err(f.error) }
    }
}

pub fn run(args: RunArgs) -> Result<ExitCode> {
    let mut config = args.models.config()?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(ExitCode::SUCCESS);
    }
    let Some(input) = args.input.clone() else {
        bail!("no INPUT given (an image, a folder of images, a video or a stream URL); see --help");
    };
    if !(args.timeout > 0.0) {
        bail!("--timeout must be positive");
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A second Ctrl-C while outputs are being closed falls through to the default handler.
        let _ = ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
        });
    }
    let selection = Selection { start: args.start, every: args.every, max: args.max_frames };
    let timeout = Duration::from_secs_f64(args.timeout);

    // Open the source first, so a bad input is refused before models load.
    let (info, items) = source::open(&input, selection, timeout, stop.clone())?;
    // Frames of a video are scheduled and tracked; unrelated images each get the whole method.
    let scheduled = info.is_video.then_some(config.schedule.mode);
    // Depth and detection on two threads (still images, or depth on every frame) run at the
    // same time: half the cores each, rather than two thread pools contending for every core.
    let split = !args.serial && scheduled.is_none_or(|m| m == ScheduleMode::EveryFrame);
    config.schedule.depth_async = !args.serial && (args.depth_async || config.schedule.depth_async);
    let beside = scheduled == Some(ScheduleMode::Adaptive) && config.schedule.depth_async;
    if (split || beside) && config.runtime.intra_threads == 0 {
        let cores = thread::available_parallelism().map_or(2, |n| n.get());
        config.runtime.intra_threads = (cores / 2).max(1);
    }
    let pipeline = Pipeline::new(&config).context("loading models")?;
    let mut sinks = open_sinks(&args, &info, config.tracker.ttc_warning_s)?;
    let frame_s = 1.0 / info.fps.unwrap_or(1.0);
    let schedule = scheduled.map(|_| Schedule { scheduler: pipeline.scheduler(), frame_s });
    // Under an adaptive schedule, depth may run on its own thread (never in a serial run).
    let runner = match (&schedule, split) {
        (Some(s), false) => Runner::Stream(StreamPipeline::new(pipeline), s.frame_s),
        _ => Runner::Frames(pipeline, schedule),
    };

    let expected = info.frames.map(|n| selection.count(n));
    let progress = Progress::new(&args, &info, expected);
    let started = Instant::now();
    let mut summary = Summary::default();
    let mut write = |done: Done| -> Result<()> {
        summary.add(&done);
        match &done.outcome {
            Ok((image, output)) => {
                for sink in sinks.iter_mut() {
                    sink.write(image, output)?;
                }
                progress.frame(Some(&output.result));
            }
            Err(error) => {
                let failed = FailedFrame {
                    index: done.index,
                    timestamp_ms: done.timestamp_ms,
                    source: done.source.clone(),
                    error: error.clone(),
                };
                for sink in sinks.iter_mut() {
                    sink.write_failed(&failed)?;
                }
                progress.failed(&failed);
            }
        }
        Ok(())
    };

    let broke_off = if args.serial {
        run_serial(items, runner, &mut write)
    } else {
        // The reader is not Send (FFmpeg contexts): reopen it on its own thread.
        drop(items);
        let reader = Reader { input: &input, selection, timeout, stop: stop.clone() };
        match runner {
            Runner::Frames(pipeline, schedule) if split => run_staged(reader, pipeline, schedule, &mut write),
            runner => run_scheduled(reader, runner, &mut write),
        }
    };
    let finish_errors: Vec<String> = sinks.iter_mut().filter_map(|s| s.finish().err()).map(|e| e.to_string()).collect();
    progress.finish();

    let elapsed = started.elapsed();
    let interrupted = stop.load(Ordering::Relaxed);
    if !args.quiet || summary.failed > 0 {
        eprintln!("{}", summary.report(elapsed, args.serial));
    }
    for e in &finish_errors {
        eprintln!("error: {e}");
    }
    if interrupted {
        eprintln!("interrupted: outputs closed after {} frame(s)", summary.frames);
    }
    match broke_off {
        Err(e) => {
            eprintln!("error: {e:#}");
            Ok(ExitCode::FAILURE)
        }
        Ok(()) if summary.failed > 0 || !finish_errors.is_empty() => Ok(ExitCode::FAILURE),
        Ok(()) if interrupted => Ok(ExitCode::from(130)),
        Ok(()) => Ok(ExitCode::SUCCESS),
    }
}

fn open_sinks(args: &RunArgs, info: &SourceInfo, ttc_warning_s: f32) -> Result<Vec<Box<dyn FrameSink>>> {
    // Output files may name folders that do not exist yet.
    let files = [args.jsonl.as_deref().filter(|p| *p != "-").map(PathBuf::from), args.mcap.clone(), args.out_video.clone()];
    for parent in files.iter().flatten().filter_map(|p| p.parent()).filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
    }
    let mut sinks: Vec<Box<dyn FrameSink>> = Vec::new();
    if let Some(path) = &args.jsonl {
        sinks.push(Box::new(JsonlSink::create(path)?));
    }
    if let Some(path) = &args.mcap {
        sinks.push(Box::new(McapSink::create(path)?.with_ttc_warning(ttc_warning_s)));
    }
    if let Some(dir) = &args.save_dir {
        sinks.push(Box::new(ImageDirSink::create(dir)?.with_ttc_warning(ttc_warning_s)));
    }
    if let Some(path) = &args.out_video {
        sinks.push(video_sink(path, info, ttc_warning_s)?);
    }
    Ok(sinks)
}

#[cfg(feature = "video")]
fn video_sink(path: &std::path::Path, info: &SourceInfo, ttc_warning_s: f32) -> Result<Box<dyn FrameSink>> {
    // Still images have no rate: one second each.
    Ok(Box::new(darf_core::sink::VideoSink::create(path, info.fps.unwrap_or(1.0))?.with_ttc_warning(ttc_warning_s)))
}

#[cfg(not(feature = "video"))]
fn video_sink(path: &std::path::Path, _info: &SourceInfo, _ttc_warning_s: f32) -> Result<Box<dyn FrameSink>> {
    bail!("{}: --out-video needs darf-cli built with the `video` feature", path.display())
}

/// A video's schedule, and the frame interval for frames without a timestamp.
struct Schedule {
    scheduler: Scheduler,
    frame_s: f64,
}

impl Schedule {
    fn time_of(&self, index: u64, timestamp_ms: Option<f64>) -> f64 {
        time_of(index, timestamp_ms, self.frame_s)
    }
}

/// A frame's time, s: its timestamp, or its index times the frame interval `frame_s`.
fn time_of(index: u64, timestamp_ms: Option<f64>, frame_s: f64) -> f64 {
    timestamp_ms.map_or(index as f64 * frame_s, |ms| ms / 1e3)
}

/// What runs the frames on one thread: the pipeline (still images, or a video scheduled every
/// frame) or a stream pipeline under an adaptive schedule, with its frame interval.
enum Runner {
    Frames(Pipeline, Option<Schedule>),
    Stream(StreamPipeline, f64),
}

impl Runner {
    fn set_focal(&mut self, focal: FocalReading) {
        match self {
            Runner::Frames(pipeline, _) => pipeline.set_focal(focal),
            Runner::Stream(stream, _) => stream.set_focal(focal),
        }
    }
}

/// Where frames are read from, reopened on the reader's own thread.
struct Reader<'a> {
    input: &'a str,
    selection: Selection,
    timeout: Duration,
    stop: Arc<AtomicBool>,
}

/// Stage one for an item: its depth, or the failure it already is.
fn depth_step(depth: &mut DepthStage, item: Item, decode_ms: f64) -> Stage2 {
    match item {
        Item::Frame { index, timestamp_ms, source, image, focal } => match depth.run(&image, &source) {
            Ok(d) => Stage2::Ready { index, timestamp_ms, source, image, focal, depth: d, decode_ms },
            Err(e) => Stage2::Done(Done { index, timestamp_ms, source, decode_ms, outcome: Err(e.to_string()) }),
        },
        Item::Failed(f) => Stage2::Done(Done::failed(f, decode_ms)),
    }
}

/// Stage two: DARF, detection and ranging of a frame with its depth (tracked, on video).
fn detect_step(detect: &mut DetectStage, schedule: Option<&mut Schedule>, next: Stage2) -> Done {
    match next {
        Stage2::Ready { index, timestamp_ms, source, image, focal, depth, decode_ms } => {
            if let Some(focal) = focal {
                detect.set_focal(focal);
            }
            let options = FrameOptions::default();
            let outcome = match schedule {
                Some(s) => {
                    // Every frame has its depth here (every-frame schedule): the first step only
                    // checks the frame's time.
                    let t = s.time_of(index, timestamp_ms);
                    s.scheduler.wants_depth(t, &image, &source).and_then(|_| {
                        detect.run_scheduled(&image, ScheduledDepth::Own(depth), index, t, &source, &options, &mut s.scheduler)
                    })
                }
                None => detect.run(&image, depth, index, &source, &options),
            };
            finish(outcome, index, timestamp_ms, source, image, decode_ms)
        }
        Stage2::Done(done) => done,
    }
}

/// One item through both networks under the video's schedule, or as a still image.
fn infer_step(runner: &mut Runner, item: Item, decode_ms: f64) -> Done {
    match item {
        Item::Frame { index, timestamp_ms, source, image, focal } => {
            if let Some(focal) = focal {
                runner.set_focal(focal);
            }
            let options = FrameOptions::default();
            let outcome = match runner {
                Runner::Frames(pipeline, Some(s)) => {
                    let t = s.time_of(index, timestamp_ms);
                    pipeline.process_scheduled(&image, index, t, &source, &options, &mut s.scheduler)
                }
                Runner::Frames(pipeline, None) => pipeline.process_with(&image, index, &source, &options),
                Runner::Stream(stream, frame_s) => {
                    stream.process(&image, index, time_of(index, timestamp_ms, *frame_s), &source, &options)
                }
            };
            finish(outcome, index, timestamp_ms, source, image, decode_ms)
        }
        Item::Failed(f) => Done::failed(f, decode_ms),
    }
}

fn finish(
    outcome: darf_core::Result<FrameOutput>,
    index: u64,
    timestamp_ms: Option<f64>,
    source: String,
    image: RgbImage,
    decode_ms: f64,
) -> Done {
    let outcome = outcome
        .map(|mut out| {
            out.result.timestamp_ms = timestamp_ms;
            (image, out)
        })
        .map_err(|e| e.to_string());
    Done { index, timestamp_ms, source, decode_ms, outcome }
}

fn run_serial(items: source::Items, mut runner: Runner, write: &mut dyn FnMut(Done) -> Result<()>) -> Result<()> {
    let mut items = items;
    loop {
        let t = Instant::now();
        let Some(item) = items.next() else { return Ok(()) };
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        write(infer_step(&mut runner, item?, decode_ms))?;
    }
}

/// What flows from the depth stage to the detect stage.
enum Stage2 {
    Ready {
        index: u64,
        timestamp_ms: Option<f64>,
        source: String,
        image: RgbImage,
        focal: Option<FocalReading>,
        depth: FrameDepth,
        decode_ms: f64,
    },
    Done(Done),
}

/// Reading, depth, detection and outputs on four threads: depth runs on every frame.
fn run_staged(
    reader: Reader<'_>,
    pipeline: Pipeline,
    mut schedule: Option<Schedule>,
    write: &mut dyn FnMut(Done) -> Result<()>,
) -> Result<()> {
    let (mut depth, mut detect) = pipeline.into_stages();
    let (to_depth, from_reader) = sync_channel::<(Item, f64)>(QUEUE);
    let (to_detect, from_depth) = sync_channel::<Stage2>(QUEUE);
    let (to_output, from_detect) = sync_channel::<Done>(QUEUE);

    thread::scope(|scope| {
        let reader = scope.spawn(move || read_stage(reader, to_depth));
        scope.spawn(move || {
            for (item, decode_ms) in from_reader {
                let next = depth_step(&mut depth, item, decode_ms);
                if to_detect.send(next).is_err() {
                    break;
                }
            }
        });
        scope.spawn(move || {
            for next in from_depth {
                let done = detect_step(&mut detect, schedule.as_mut(), next);
                if to_output.send(done).is_err() {
                    break;
                }
            }
        });
        write_all(from_detect, reader, write)
    })
}

/// Reading, inference under the schedule (which decides when depth runs, and may run it on a
/// thread of its own) and outputs on three threads.
fn run_scheduled(reader: Reader<'_>, mut runner: Runner, write: &mut dyn FnMut(Done) -> Result<()>) -> Result<()> {
    let (to_infer, from_reader) = sync_channel::<(Item, f64)>(QUEUE);
    let (to_output, from_infer) = sync_channel::<Done>(QUEUE);
    thread::scope(|scope| {
        let reader = scope.spawn(move || read_stage(reader, to_infer));
        scope.spawn(move || {
            for (item, decode_ms) in from_reader {
                let done = infer_step(&mut runner, item, decode_ms);
                if to_output.send(done).is_err() {
                    break;
                }
            }
        });
        write_all(from_infer, reader, write)
    })
}

/// Outputs on the calling thread: sinks need not be Send, and their errors end the run.
fn write_all(
    from: std::sync::mpsc::Receiver<Done>,
    reader: thread::ScopedJoinHandle<'_, Result<()>>,
    write: &mut dyn FnMut(Done) -> Result<()>,
) -> Result<()> {
    let mut result = Ok(());
    for done in from {
        if let Err(e) = write(done) {
            result = Err(e);
            break;
        }
    }
    // Dropping the receiver (on error) stops the stages upstream.
    let read = reader.join().unwrap_or_else(|_| Err(anyhow::anyhow!("the reader thread panicked")));
    result.and(read)
}

fn read_stage(reader: Reader<'_>, out: SyncSender<(Item, f64)>) -> Result<()> {
    let (_, mut items) = source::open(reader.input, reader.selection, reader.timeout, reader.stop)?;
    loop {
        let t = Instant::now();
        let Some(item) = items.next() else { return Ok(()) };
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        if out.send((item?, decode_ms)).is_err() {
            return Ok(());
        }
    }
}

/// The progress bar (video) or per-frame lines (images) on standard error.
struct Progress {
    bar: Option<tracing::Span>,
    lines: bool,
}

impl Progress {
    fn new(args: &RunArgs, info: &SourceInfo, expected: Option<u64>) -> Self {
        if args.quiet {
            return Progress { bar: None, lines: false };
        }
        if !info.is_video {
            return Progress { bar: None, lines: true };
        }
        let span = tracing::info_span!("frames");
        let template = if expected.is_some() {
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames  {per_sec}  ETA {eta}"
        } else {
            "{spinner} [{elapsed_precise}] {pos} frames  {per_sec}"
        };
        if let Ok(style) = ProgressStyle::with_template(template) {
            span.pb_set_style(&style);
        }
        if let Some(n) = expected {
            span.pb_set_length(n);
        }
        span.pb_start();
        Progress { bar: Some(span), lines: false }
    }

    fn frame(&self, result: Option<&FrameResult>) {
        if let Some(span) = &self.bar {
            span.pb_inc(1);
        } else if let (true, Some(r)) = (self.lines, result) {
            tracing_indicatif::suspend_tracing_indicatif(|| eprintln!("{}", summary_line(r)));
        }
    }

    fn failed(&self, failed: &FailedFrame) {
        tracing_indicatif::suspend_tracing_indicatif(|| eprintln!("error: frame {} ({}): {}", failed.index, failed.source, failed.error));
        if let Some(span) = &self.bar {
            span.pb_inc(1);
        }
    }

    fn finish(self) {
        drop(self.bar);
    }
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

/// Counts and per-stage times over the run.
#[derive(Default)]
struct Summary {
    frames: u64,
    failed: u64,
    decode: Vec<f64>,
    depth: Vec<f64>,
    darf: Vec<f64>,
    detect: Vec<f64>,
    ranging: Vec<f64>,
    /// Frames the depth net ran on, and frames by where the detector looked.
    depth_runs: u64,
    detect_full: u64,
    detect_none: u64,
}

impl Summary {
    fn add(&mut self, done: &Done) {
        self.decode.push(done.decode_ms);
        match &done.outcome {
            Ok((_, out)) => {
                self.frames += 1;
                let t = &out.result.timings_ms;
                let ran = out.result.ran;
                self.depth_runs += u64::from(ran.depth);
                self.detect_full += u64::from(ran.detect == DetectPass::Full);
                self.detect_none += u64::from(ran.detect == DetectPass::None);
                // Medians of the passes that ran: skipped passes cost nothing.
                if ran.depth {
                    self.depth.push(t.depth);
                }
                self.darf.push(t.darf);
                self.detect.push(t.detect);
                self.ranging.push(t.ranging);
            }
            Err(_) => self.failed += 1,
        }
    }

    fn report(&mut self, elapsed: Duration, serial: bool) -> String {
        let secs = elapsed.as_secs_f64();
        let fps = if secs > 0.0 { self.frames as f64 / secs } else { 0.0 };
        format!(
            "{} frame(s) processed, {} failed, {:.1} s, {fps:.2} frames/s ({}); depth on {}, detector on the full frame {}, on crops {}, none {}; median ms: decode {:.1}, depth {:.1}, darf {:.2}, detect {:.1}, ranging {:.2}",
            self.frames,
            self.failed,
            secs,
            if serial { "serial" } else { "staged" },
            self.depth_runs,
            self.detect_full,
            self.frames - self.detect_full - self.detect_none,
            self.detect_none,
            median(&mut self.decode),
            median(&mut self.depth),
            median(&mut self.darf),
            median(&mut self.detect),
            median(&mut self.ranging),
        )
    }
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}
