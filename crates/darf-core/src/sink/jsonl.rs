//! One JSON object per line per frame (`schema/frame.schema.json`).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use image::RgbImage;

use super::{FailedFrame, FrameSink};
use crate::error::{Error, Result};
use crate::pipeline::FrameOutput;

/// Writes each frame's result as a JSON line, flushed per line so a reader (or a crash) never
/// sees half a line; failed frames become `{"frame", "source", "error"}` lines.
pub struct JsonlSink {
    out: Box<dyn Write>,
    name: String,
}

impl JsonlSink {
    /// Writes to `path`, or to standard output for `-`.
    pub fn create(path: &str) -> Result<Self> {
        let out: Box<dyn Write> = if path == "-" {
            Box::new(std::io::stdout())
        } else {
            let file = File::create(Path::new(path)).map_err(|source| Error::Io { path: path.into(), error: source })?;
            Box::new(BufWriter::new(file))
        };
        Ok(JsonlSink { out, name: path.to_owned() })
    }

    fn line(&mut self, text: &str) -> Result<()> {
        let name = &self.name;
        let io = |source| Error::Io { path: name.into(), error: source };
        self.out.write_all(text.as_bytes()).map_err(io)?;
        self.out.write_all(b"\n").map_err(io)?;
        self.out.flush().map_err(io)
    }
}

impl FrameSink for JsonlSink {
    fn write(&mut self, _image: &RgbImage, output: &FrameOutput) -> Result<()> {
        self.line(&output.result.to_json_line())
    }

    fn write_failed(&mut self, failed: &FailedFrame) -> Result<()> {
        let mut line = serde_json::json!({"frame": failed.index, "source": failed.source, "error": failed.error});
        if let Some(ts) = failed.timestamp_ms {
            line["timestamp_ms"] = ts.into();
        }
        self.line(&line.to_string())
    }

    fn finish(&mut self) -> Result<()> {
        self.out.flush().map_err(|source| Error::Io { path: self.name.clone().into(), error: source })
    }
}
