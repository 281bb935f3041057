//! # darf-core
//!
//! Depth-aware object detection and ranging for one ordinary camera.
//!
//! Per frame: a depth network estimates depth ([`depth`]), the Depth-Aware ROI Filter keeps the
//! near region ([`darf`]), the detector runs only on that region ([`roi`]), and each object gets
//! a distance in metres ([`ranging`]). [`Pipeline`] runs the whole method.
//!
//! ```no_run
//! use darf_core::{Config, Pipeline};
//!
//! # fn main() -> darf_core::Result<()> {
//! let config = Config::default().with_models_dir("../shared/models");
//! let mut pipeline = Pipeline::new(&config)?;
//! let frame = image::open("../shared/data/kitti/image_2/000003.png").unwrap().to_rgb8();
//! let result = pipeline.process(&frame, 0, "000003.png")?;
//! for det in &result.detections {
//!     println!("{} at {:.1} m", det.class, det.distance_m.unwrap_or(f32::NAN));
//! }
//! # Ok(())
//! # }
//! ```

pub mod error;
pub mod geometry;
pub mod preprocess;
pub mod runtime;
pub mod depth;
pub mod detect;
pub mod darf;

pub use error::{Error, Result};
pub use geometry::BBox;
