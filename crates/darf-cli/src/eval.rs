//! `darf-cli eval kitti DIR`: every ranging method against KITTI labels, side by side.
//! `darf-cli eval kitti-tracking DIR`: the tracker over a KITTI tracking sequence.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, ensure, Context, Result};
use darf_core::ranging::camera::Camera;
use darf_core::eval::{evaluate_kitti, track_frames, EvalOptions};
use darf_core::eval::kitti::{read_track_labels, Dataset};
use darf_core::eval::gap::{gap_interval, GapInterval};
use darf_core::eval::mot::{evaluate_tracking, paired, PairedScores, TrackingEvalOptions, GAP_LEVEL};
use darf_core::Pipeline;

use darf_core::args::ModelArgs;

use crate::source::{self, Item, Selection};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    target: Target,
}

#[derive(Debug, clap::Subcommand)]
enum Target {
    /// A folder in KITTI object layout: image_2/, label_2/, calib/.
    Kitti(CommonArgs),
    /// A KITTI tracking sequence: video.mp4, label_02/NNNN.txt, calib/NNNN.txt. Scores the
    /// tracker (MOTA, IDF1, ID switches), its distances and its closing speeds.
    KittiTracking(TrackingArgs),
}

#[derive(Debug, clap::Args)]
struct TrackingArgs {
    #[command(flatten)]
    common: CommonArgs,

    /// Run the sequence a second time under this schedule (e.g. every-frame) and report it
    /// beside the first, with both runs' distance and closing-speed errors on the labelled
    /// objects both matched.
    #[arg(long, value_name = "MODE")]
    compare: Option<darf_core::schedule::ScheduleMode>,

    /// Run the part once per offset, started that many frames after --start (e.g. 0,2,4,6;
    /// each run --max-frames long), and report every run with the means, least and most of
    /// its scores: the schedule's passes fall on other frames from another start.
    #[arg(long, value_name = "FRAMES", value_delimiter = ',')]
    offsets: Vec<u64>,

    /// Run up to this many frames before each run's start through the pipeline unscored, so
    /// that the part is scored with its tracks and schedule already under way, as inside a
    /// longer drive, rather than from a cold start on its first frame.
    #[arg(long, value_name = "FRAMES", default_value_t = 0)]
    warm_up: u64,
}

#[derive(Debug, clap::Args)]
struct CommonArgs {
    /// The dataset folder, in the layout of the target.
    dir: PathBuf,

    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,

    /// Evaluate only the first N frames (from --start).
    #[arg(long, value_name = "N")]
    max_frames: Option<usize>,

    /// Skip the frames before this index (kitti-tracking: a part of the sequence).
    #[arg(long, value_name = "INDEX", default_value_t = 0)]
    start: u64,

    /// No per-frame progress on standard error.
    #[arg(long, short)]
    quiet: bool,

    /// Hide the calibration files from the pipeline: the camera is self-calibrated from the
    /// frames (kitti: in a first pass, then used for all; kitti-tracking: online, as on a
    /// video of one's own) and reported against the true one. Labels still score.
    #[arg(long)]
    self_calibrate: bool,

    #[command(flatten)]
    models: ModelArgs,
}

pub fn run(args: Args) -> Result<std::process::ExitCode> {
    match args.target {
        Target::Kitti(args) => kitti(args),
        Target::KittiTracking(args) => kitti_tracking(args),
    }
}

/// The camera height: the option's, else the configured camera's, else KITTI's 1.65 m.
fn camera_height(args: &CommonArgs, config: &darf_core::Config) -> f64 {
    args.models.camera_height.or(config.camera.as_ref().map(|c| c.height_m)).unwrap_or(1.65)
}

fn print_report<T: serde::Serialize>(json: bool, report: &T, table: impl FnOnce() -> String) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", table());
    }
    Ok(())
}

fn kitti(args: CommonArgs) -> Result<std::process::ExitCode> {
    let mut config = args.models.config()?;
    // The intrinsics come from each frame's calibration file; the camera section only gives the height.
    let height = camera_height(&args, &config);
    config.camera = None;
    let dataset = Dataset::open(&args.dir)?;
    ensure!(!dataset.stems.is_empty(), "{}: no images in image_2/", args.dir.display());
    let mut pipeline = Pipeline::new(&config).context("loading models")?;
    let options = EvalOptions { camera_height_m: height, max_frames: args.max_frames, self_calibrate: args.self_calibrate, ..EvalOptions::default() };
    let bar = crate::progress::frames(dataset.stems.len() as u64, args.quiet);
    let (report, _) = evaluate_kitti(&mut pipeline, &dataset, &options, |i, _, stem| {
        bar.set_position(i as u64 + 1);
        bar.set_message(stem.to_owned());
    })?;
    bar.finish_and_clear();
    print_report(args.json, &report, || report.table())?;
    Ok(std::process::ExitCode::SUCCESS)
}

/// A tracking sequence's files: `video.mp4`, its one label file in `label_02/` and the
/// calibration file of the same name in `calib/`.
struct Sequence {
    video: PathBuf,
    labels: PathBuf,
    calib: PathBuf,
}

impl Sequence {
    fn find(dir: &Path) -> Result<Self> {
        const LAYOUT: &str = "a KITTI tracking sequence folder holds video.mp4, label_02/NNNN.txt and calib/NNNN.txt";
        ensure!(dir.is_dir(), "{}: not a folder ({LAYOUT})", dir.display());
        let video = dir.join("video.mp4");
        ensure!(video.is_file(), "{}: missing ({LAYOUT})", video.display());
        let label_dir = dir.join("label_02");
        let labels: Vec<PathBuf> = match std::fs::read_dir(&label_dir) {
            Ok(entries) => entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "txt"))
                .collect(),
            Err(e) => bail!("{}: cannot list the labels: {e} ({LAYOUT})", label_dir.display()),
        };
        let labels = match <[PathBuf; 1]>::try_from(labels) {
            Ok([one]) => one,
            Err(v) if v.is_empty() => bail!("{}: no label file (.txt) ({LAYOUT})", label_dir.display()),
            Err(v) => bail!("{}: {} label files, expected the one of this sequence", label_dir.display(), v.len()),
        };
        let name = labels.file_name().context("label file without a name")?;
        let calib = dir.join("calib").join(name);
        ensure!(calib.is_file(), "{}: missing, the calibration for {} ({LAYOUT})", calib.display(), labels.display());
        Ok(Sequence { video, labels, calib })
    }
}

fn kitti_tracking(args: TrackingArgs) -> Result<std::process::ExitCode> {
    let common = &args.common;
    let mut config = common.models.config()?;
    ensure!(config.tracker.enabled, "eval kitti-tracking scores the tracker: with --no-track (or tracker.enabled = false) there is nothing to evaluate");
    let sequence = Sequence::find(&common.dir)?;
    let labels = read_track_labels(&sequence.labels)?;
    // The sequence's own camera, so that ground-plane and fused ranging work.
    let camera = Camera::from_kitti_calib(&sequence.calib, camera_height(common, &config))?;
    config.camera = None;

    let score = |start: u64| -> Result<TrackingCostReport> {
        let mut report = score_sequence(common, start, args.warm_up, &config, &sequence, &labels, &camera)?;
        if let Some(mode) = args.compare {
            let mut other = config.clone();
            other.schedule.mode = mode;
            let other = score_sequence(common, start, args.warm_up, &other, &sequence, &labels, &camera)?;
            report.compare = Some(Box::new(Comparison { paired: paired(&report.accuracy, &other.accuracy), report: other }));
        }
        Ok(report)
    };
    if args.offsets.is_empty() {
        let report = score(common.start)?;
        print_report(common.json, &report, || report.table())?;
    } else {
        let starts: Vec<u64> = args.offsets.iter().map(|o| common.start + o).collect();
        // Each start must be in the video, checked before hours of runs rather than after.
        let video = sequence.video.to_string_lossy().into_owned();
        let (info, _) = source::open(&video, Selection { start: 0, every: 1, max: Some(0) }, Duration::from_secs(10), Arc::new(AtomicBool::new(false)))?;
        if let (Some(frames), Some(&last)) = (info.frames, starts.iter().max()) {
            ensure!(last < frames, "--offsets: the run started {} frame(s) after --start begins at frame {last}, but {video} has {frames} frames", last - common.start);
        }
        let runs = starts
            .iter()
            .map(|&start| score(start).with_context(|| format!("the run started {} frame(s) after --start", start - common.start)))
            .collect::<Result<Vec<_>>>()?;
        let report = OffsetsReport::new(starts, runs);
        print_report(common.json, &report, || report.table())?;
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// `--offsets`: the runs from each start, and their scores' spread.
#[derive(Debug, serde::Serialize)]
struct OffsetsReport {
    /// The frame each run started at.
    starts: Vec<u64>,
    /// Each score's mean, least and most over the runs (where every run has it).
    summary: std::collections::BTreeMap<&'static str, Spread>,
    /// With `--compare`: the mean paired smoothed distance gap and its interval, the labelled
    /// objects resampled for all runs at once.
    #[serde(skip_serializing_if = "Option::is_none")]
    paired_gap: Option<GapInterval>,
    runs: Vec<TrackingCostReport>,
}

#[derive(Debug, serde::Serialize)]
struct Spread {
    mean: f64,
    min: f64,
    max: f64,
}

/// The scores `--offsets` summarises, by name.
type Score = (&'static str, fn(&TrackingCostReport) -> Option<f64>);

const SCORES: [Score; 14] = [
    ("cost_ratio", |r| Some(r.cost_ratio)),
    ("depth_ratio", |r| Some(r.depth_ratio)),
    ("near_recall", |r| r.accuracy.near_recall),
    ("mota", |r| r.accuracy.mota),
    ("idf1", |r| r.accuracy.idf1),
    ("distance_abs_rel_median_raw", |r| r.accuracy.distance_abs_rel_median_raw),
    ("distance_abs_rel_median_smoothed", |r| r.accuracy.distance_abs_rel_median_smoothed),
    ("closing_speed_mae_mps", |r| r.accuracy.closing_speed_mae_mps),
    ("compare.cost_ratio", |r| Some(r.compare.as_ref()?.report.cost_ratio)),
    ("compare.near_recall", |r| r.compare.as_ref()?.report.accuracy.near_recall),
    ("compare.distance_abs_rel_median_smoothed", |r| r.compare.as_ref()?.report.accuracy.distance_abs_rel_median_smoothed),
    ("compare.closing_speed_mae_mps", |r| r.compare.as_ref()?.report.accuracy.closing_speed_mae_mps),
    ("paired.distance_abs_rel_median_smoothed", |r| r.compare.as_ref()?.paired.distance_abs_rel_median_smoothed[0]),
    ("paired.compare.distance_abs_rel_median_smoothed", |r| r.compare.as_ref()?.paired.distance_abs_rel_median_smoothed[1]),
];

impl OffsetsReport {
    fn new(starts: Vec<u64>, runs: Vec<TrackingCostReport>) -> Self {
        let summary = SCORES
            .iter()
            .filter_map(|(name, score)| {
                let v: Vec<f64> = runs.iter().map(score).collect::<Option<_>>()?;
                (!v.is_empty()).then(|| {
                    let spread = Spread {
                        mean: v.iter().sum::<f64>() / v.len() as f64,
                        min: v.iter().copied().fold(f64::INFINITY, f64::min),
                        max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                    };
                    (*name, spread)
                })
            })
            .collect();
        let paired: Vec<&PairedScores> = runs.iter().filter_map(|r| Some(&r.compare.as_ref()?.paired)).collect();
        let paired_gap = if paired.len() == runs.len() { gap_interval(&paired, GAP_LEVEL) } else { None };
        OffsetsReport { starts, summary, paired_gap, runs }
    }

    fn table(&self) -> String {
        let mut out = String::new();
        for (start, run) in self.starts.iter().zip(&self.runs) {
            out.push_str(&format!("started at frame {start}:\n{}\n", run.table()));
        }
        out.push_str(&format!("over the {} runs, mean (least – most):\n", self.runs.len()));
        for (name, s) in &self.summary {
            out.push_str(&format!("  {name:50} {:.4} ({:.4} – {:.4})\n", s.mean, s.min, s.max));
        }
        if let Some(g) = &self.paired_gap {
            out.push_str(&format!("  paired smoothed distance gap {}\n", gap_text(g)));
        }
        out
    }
}

/// A gap and its interval in points: `+0.56 points (90 % interval -0.58 to +1.20 over 11 labelled objects)`.
fn gap_text(g: &GapInterval) -> String {
    format!("{:+.2} points ({:.0} % interval {:+.2} to {:+.2} over {} labelled object{})", g.gap * 100.0, g.level * 100.0, g.low * 100.0, g.high * 100.0, g.objects, if g.objects == 1 { "" } else { "s" })
}

/// One run of the configured pipeline over the sequence from frame `start`, scored, after up to
/// `warm_up` frames before it run unscored.
fn score_sequence(
    args: &CommonArgs,
    start: u64,
    warm_up: u64,
    config: &darf_core::Config,
    sequence: &Sequence,
    labels: &[darf_core::eval::kitti::TrackLabel],
    camera: &Camera,
) -> Result<TrackingCostReport> {
    let video = sequence.video.to_string_lossy().into_owned();
    let first = start.saturating_sub(warm_up);
    let selection = Selection { start: first, every: 1, max: args.max_frames.map(|n| n as u64 + (start - first)) };
    let (info, items) = source::open(&video, selection, Duration::from_secs(10), Arc::new(AtomicBool::new(false)))?;
    let mut pipeline = Pipeline::new(config).context("loading models")?;
    if !args.self_calibrate {
        pipeline.set_camera(Some(*camera))?;
    }
    // Untimed passes of both networks, so that their set-up is in no timing; the video's
    // focal length (a container tag) holds for all its frames.
    if let Some(Ok(Item::Frame { image, focal, .. })) = source::open(&video, Selection { start: 0, every: 1, max: Some(1) }, Duration::from_secs(10), Arc::new(AtomicBool::new(false)))?.1.next() {
        if let Some(focal) = focal {
            pipeline.set_focal(focal);
        }
        for _ in 0..darf_core::runtime::WARM_UP_RUNS {
            pipeline.process(&image, 0, &video)?;
            darf_core::roi::detect_full(pipeline.detector(), &image, config.detector.imgsz, &config.detector.thresholds())?;
        }
    }

    let bar = crate::progress::frames(info.frames.map_or(0, |n| selection.count(n)), args.quiet);
    let frame_ms = 1e3 / info.fps.unwrap_or(10.0);
    // Undecodable frames are skipped (the evaluation scores only the frames it is given); a
    // video that breaks off is an error.
    let mut broke_off = None;
    let frames = items
        .map_while(|item| match item {
            Ok(Item::Frame { index, timestamp_ms, image, .. }) => {
                Some(Some((index, timestamp_ms.unwrap_or(index as f64 * frame_ms), image)))
            }
            Ok(Item::Failed(f)) => {
                bar.suspend(|| eprintln!("warning: {}: frame {} skipped: {}", f.source, f.index, f.error));
                bar.inc(1);
                Some(None)
            }
            Err(e) => {
                broke_off = Some(e);
                None
            }
        })
        .flatten();
    let mut stream = darf_core::StreamPipeline::new(pipeline);
    let run = track_frames(&mut stream, &video, frames, true, start, |r| {
        bar.inc(1);
        bar.set_message(format!("frame {}", r.frame));
    })?;
    let tracked = &run.frames;
    bar.finish_and_clear();
    ensure!(!tracked.is_empty(), "{video}: no frame could be decoded{}", broke_off.as_ref().map_or(String::new(), |e| format!(" ({e:#})")));
    // A video cut short is scored on the frames it has, as `darf-cli` would run them.
    let broke_off = broke_off.map(|e| format!("the video broke off after {} frame(s): {e:#}; only those are scored", tracked.len()));
    if let Some(note) = &broke_off {
        eprintln!("warning: {video}: {note}");
    }
    let accuracy = evaluate_tracking(labels, tracked, &TrackingEvalOptions::default());
    let detector_ms = run.detector_ms_per_frame.unwrap_or(f64::NAN);
    Ok(TrackingCostReport {
        schedule: stream.scheduler().mode().as_str(),
        depth_beside: stream.depth_beside(),
        ms_per_frame: run.ms_per_frame,
        p95_frame_wall_ms: run.p95_frame_wall_ms,
        max_frame_wall_ms: run.max_frame_wall_ms,
        detector_ms_per_frame: detector_ms,
        cost_ratio: run.ms_per_frame / detector_ms,
        depth_ms_per_frame: run.depth_ms_per_frame,
        depth_ratio: run.depth_ms_per_frame / detector_ms,
        runs: run.counts,
        camera: stream.camera_estimate().cloned().map(|estimate| darf_core::eval::CameraCheck::new(estimate, camera)),
        broke_off,
        accuracy,
        compare: None,
    })
}

/// `--compare`: the second run, and both runs on the objects both matched.
#[derive(Debug, serde::Serialize)]
struct Comparison {
    /// `[this run, the compared one]` on the labelled objects both matched.
    paired: PairedScores,
    report: TrackingCostReport,
}

/// `eval kitti-tracking`'s report: the tracking accuracy, and what the configured pipeline cost
/// against the same detector alone on every full frame.
#[derive(Debug, serde::Serialize)]
struct TrackingCostReport {
    schedule: &'static str,
    /// The depth net ran on its own thread beside the frames.
    depth_beside: bool,
    /// Mean compute time of the whole pipeline per frame, ms (each stage's time, a depth pass
    /// once, on whichever thread).
    ms_per_frame: f64,
    /// The caller's wait for a frame's result, ms: 95th percentile and longest.
    p95_frame_wall_ms: f64,
    max_frame_wall_ms: f64,
    /// Mean wall time of the detector alone on each full frame, timed interleaved, ms.
    detector_ms_per_frame: f64,
    /// `ms_per_frame / detector_ms_per_frame`.
    cost_ratio: f64,
    /// The depth net's mean cost per frame, ms, and its ratio to the detector's.
    depth_ms_per_frame: f64,
    depth_ratio: f64,
    /// Frames by what ran on them.
    runs: darf_core::schedule::ScheduleCounts,
    /// With --self-calibrate: the camera found by the end, against the sequence's.
    #[serde(skip_serializing_if = "Option::is_none")]
    camera: Option<darf_core::eval::CameraCheck>,
    /// Where the video broke off before its end, and how much of it was scored.
    #[serde(skip_serializing_if = "Option::is_none")]
    broke_off: Option<String>,
    #[serde(flatten)]
    accuracy: darf_core::eval::mot::TrackingReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    compare: Option<Box<Comparison>>,
}

impl TrackingCostReport {
    fn table(&self) -> String {
        let r = &self.runs;
        let mut out = format!(
            "{}schedule {}: {:.1} ms per frame against {:.1} ms for the detector alone: cost_ratio {:.3} (depth {:.1} ms per frame, {:.2}× the detector)\n\
             runs over {} frames: depth {}{}, detector on the full frame {}, on crops {}, none {} ({} picture jumps); a frame's result took {:.1} ms at the 95th percentile, {:.1} ms at most\n",
            self.accuracy.table(),
            self.schedule,
            self.ms_per_frame,
            self.detector_ms_per_frame,
            self.cost_ratio,
            self.depth_ms_per_frame,
            self.depth_ratio,
            r.frames,
            r.depth,
            if self.depth_beside { " (on its own thread)" } else { "" },
            r.detect_full,
            r.detect_roi,
            r.detect_none,
            r.jumps,
            self.p95_frame_wall_ms,
            self.max_frame_wall_ms,
        );
        if let Some(c) = &self.compare {
            let pct = |v: Option<f64>| v.map_or("–".to_owned(), |v| format!("{:.1} %", v * 100.0));
            let mps = |v: Option<f64>| v.map_or("–".to_owned(), |v| format!("{v:.2} m/s"));
            let (p, other) = (&c.paired, c.report.schedule);
            out.push_str(&format!(
                "\ncompared with schedule {other}:\n{}on the {} objects both matched, smoothed distance error {} ({}) against {} ({other}), per-frame {} against {}; closing speed on {}: {} against {}\n",
                c.report.table(),
                p.n_distance_samples,
                pct(p.distance_abs_rel_median_smoothed[0]),
                self.schedule,
                pct(p.distance_abs_rel_median_smoothed[1]),
                pct(p.distance_abs_rel_median_raw[0]),
                pct(p.distance_abs_rel_median_raw[1]),
                p.n_speed_samples,
                mps(p.closing_speed_mae_mps[0]),
                mps(p.closing_speed_mae_mps[1]),
            ));
            if let Some(g) = &p.gap {
                out.push_str(&format!("  gap {}\n", gap_text(g)));
            }
            // The objects that hold most of the gap, where this run does worse.
            for o in p.by_object.iter().filter(|o| o.excess > 0.0).take(3) {
                out.push_str(&format!(
                    "  labelled track {}: {} against {} on {} frames (excess {:.2})\n",
                    o.track_id,
                    pct(o.distance_abs_rel_median_smoothed[0]),
                    pct(o.distance_abs_rel_median_smoothed[1]),
                    o.n_distance_samples,
                    o.excess,
                ));
            }
        }
        out
    }
}
