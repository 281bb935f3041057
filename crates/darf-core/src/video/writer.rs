//! Encoding: RGB frames → H.264 in an MP4 that standard players open.

use std::path::Path;

use ffmpeg_next as ff;
use ff::software::scaling;
use ff::util::frame::video::Video as AvFrame;
use image::RgbImage;

use crate::error::{Error, Result};

/// Writes frames of one size at a fixed frame rate to an H.264 MP4 (libx264 where FFmpeg has it).
///
/// Call [`VideoWriter::finish`] to flush the encoder and write the index; a writer dropped
/// without it still finishes the file.
pub struct VideoWriter {
    output: ff::format::context::Output,
    encoder: ff::encoder::Video,
    scaler: scaling::Context,
    rgb: AvFrame,
    yuv: AvFrame,
    encoder_tb: ff::Rational,
    stream_tb: ff::Rational,
    width: u32,
    height: u32,
    next_pts: i64,
    path: String,
    finished: bool,
}

impl VideoWriter {
    /// Creates `path` for `width × height` frames at `fps` (sizes are rounded down to even).
    pub fn create(path: &Path, width: u32, height: u32, fps: f64) -> Result<Self> {
        super::init()?;
        let name = path.display().to_string();
        let err = |detail: String| Error::Video { source_name: name.clone(), detail };
        let (w, h) = (width & !1, height & !1);
        if w == 0 || h == 0 {
            return Err(err(format!("cannot encode {width}×{height} frames")));
        }
        let rate = ff::Rational::new((fps.max(1.0) * 1000.0).round() as i32, 1000).reduce();
        let encoder_tb = rate.invert();
        let mut output = ff::format::output(&path).map_err(|e| err(format!("cannot create: {e}")))?;
        let codec = ff::encoder::find_by_name("libx264")
            .or_else(|| ff::encoder::find(ff::codec::Id::H264))
            .ok_or_else(|| err("FFmpeg has no H.264 encoder".into()))?;
        let global_header = output.format().flags().contains(ff::format::Flags::GLOBAL_HEADER);
        let mut stream = output.add_stream(codec).map_err(|e| err(format!("cannot add a video stream: {e}")))?;
        let mut context = ff::codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()
            .map_err(|e| err(format!("H.264 encoder: {e}")))?;
        context.set_width(w);
        context.set_height(h);
        context.set_format(ff::format::Pixel::YUV420P);
        context.set_time_base(encoder_tb);
        context.set_frame_rate(Some(rate));
        if global_header {
            context.set_flags(ff::codec::Flags::GLOBAL_HEADER);
        }
        let mut options = ff::Dictionary::new();
        options.set("preset", "veryfast");
        options.set("crf", "23");
        let encoder = context.open_as_with(codec, options).map_err(|e| err(format!("cannot open the H.264 encoder: {e}")))?;
        stream.set_parameters(&encoder);
        stream.set_time_base(encoder_tb);
        let mut header = ff::Dictionary::new();
        header.set("movflags", "+faststart");
        output.write_header_with(header).map_err(|e| err(format!("cannot write the header: {e}")))?;
        let stream_tb = output.stream(0).map(|s| s.time_base()).unwrap_or(encoder_tb);
        let scaler = scaling::Context::get(
            ff::format::Pixel::RGB24,
            w,
            h,
            ff::format::Pixel::YUV420P,
            w,
            h,
            scaling::Flags::BILINEAR,
        )
        .map_err(|e| err(format!("colour conversion: {e}")))?;
        Ok(VideoWriter {
            output,
            encoder,
            scaler,
            rgb: AvFrame::new(ff::format::Pixel::RGB24, w, h),
            yuv: AvFrame::empty(),
            encoder_tb,
            stream_tb,
            width: w,
            height: h,
            next_pts: 0,
            path: name,
            finished: false,
        })
    }

    fn error(&self, detail: String) -> Error {
        Error::Video { source_name: self.path.clone(), detail }
    }

    /// Appends one frame; a frame of another size is cropped or padded to the video's.
    pub fn write(&mut self, image: &RgbImage) -> Result<()> {
        let stride = self.rgb.stride(0);
        let (w, h) = (self.width as usize, self.height as usize);
        let (iw, ih) = (image.width() as usize, image.height() as usize);
        let raw = image.as_raw();
        let data = self.rgb.data_mut(0);
        for y in 0..h {
            let row = &mut data[y * stride..y * stride + w * 3];
            if y < ih {
                let n = w.min(iw) * 3;
                row[..n].copy_from_slice(&raw[y * iw * 3..y * iw * 3 + n]);
                row[n..].fill(0);
            } else {
                row.fill(0);
            }
        }
        self.scaler.run(&self.rgb, &mut self.yuv).map_err(|e| self.error(format!("colour conversion: {e}")))?;
        self.yuv.set_pts(Some(self.next_pts));
        self.next_pts += 1;
        self.encoder.send_frame(&self.yuv).map_err(|e| self.error(format!("encoding: {e}")))?;
        self.drain()
    }

    fn drain(&mut self) -> Result<()> {
        let mut packet = ff::Packet::empty();
        while self.encoder.receive_packet(&mut packet).is_ok() {
            packet.set_stream(0);
            // One frame long: without it the muxer gives the last frame no duration and
            // players drop it.
            packet.set_duration(1);
            packet.rescale_ts(self.encoder_tb, self.stream_tb);
            packet.write_interleaved(&mut self.output).map_err(|e| self.error(format!("writing: {e}")))?;
        }
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.next_pts as u64
    }

    /// Flushes the encoder and writes the MP4 index.
    pub fn finish(mut self) -> Result<()> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<()> {
        if self.finished {
            return Ok(());
        }
        self.finished = true;
        self.encoder.send_eof().map_err(|e| self.error(format!("encoding: {e}")))?;
        self.drain()?;
        self.output.write_trailer().map_err(|e| self.error(format!("cannot finish the file: {e}")))
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        if let Err(e) = self.finish_inner() {
            tracing::warn!("{e}");
        }
    }
}
