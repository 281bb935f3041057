//! # darf-core
//!
//! Depth-aware object detection and ranging for one ordinary camera.
//!
//! Per frame: a depth network estimates depth ([`depth`]), the Depth-Aware ROI Filter keeps the
//! near region ([`darf`]), the detector runs only on that region ([`roi`]), and each object gets
//! a distance in metres ([`ranging`]). [`Pipeline`] runs the whole method; each stage sits behind
//! a small trait ([`depth::DepthEstimator`], [`detect::Detector`]) so another network is one file.
//!
//! ```no_run
//! use darf_core::{Config, Pipeline};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = Config::default().with_models_dir("../shared/models");
//! let mut pipeline = Pipeline::new(&config)?;
//! let frame = image::open("../shared/data/kitti/image_2/000003.png")?.to_rgb8();
//! let result = pipeline.process(&frame, 0, "000003.png")?;
//! for det in &result.detections {
//!     println!("{} {:.2} at {:?} m", det.class, det.confidence, det.distance_m);
//! }
//! # Ok(())
//! # }
//! ```

pub mod annotate;
#[cfg(feature = "clap")]
pub mod args;
pub mod config;
pub mod darf;
pub mod depth;
pub mod detect;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod input;
pub mod output;
pub mod pipeline;
pub mod preprocess;
pub mod ranging;
pub mod roi;
pub mod runtime;
pub mod schedule;
pub mod sink;
mod stats;
pub mod stream;
pub mod track;
#[cfg(feature = "video")]
pub mod video;

pub use config::Config;
pub use error::{Error, Result};
pub use geometry::BBox;
pub use output::FrameResult;
pub use pipeline::{DepthStage, DetectStage, FrameDepth, FrameOptions, FrameOutput, Pipeline, ScheduledDepth};
pub use stream::StreamPipeline;
