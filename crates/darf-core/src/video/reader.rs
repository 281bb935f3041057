//! Decoding: packets of the best video stream → RGB frames in presentation order.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ffmpeg_next as ff;
use ff::format::context::Input;
use ff::software::scaling;
use ff::util::frame::video::Video as AvFrame;
use image::{imageops, RgbImage};

use crate::error::{Error, Result};
use crate::ranging::focal::{focal_from_tags, FocalReading};

/// How a video is opened and read.
#[derive(Debug, Clone)]
pub struct VideoOptions {
    /// Give up when opening, or reading the next packet, takes longer than this (stream URLs
    /// that cannot be reached or stop sending).
    pub timeout: Duration,
    /// Set to stop reading (Ctrl-C): the reader ends as if the stream ended.
    pub stop: Arc<AtomicBool>,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions { timeout: Duration::from_secs(10), stop: Arc::new(AtomicBool::new(false)) }
    }
}

/// What the container says about the video stream.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// Frame size after the display rotation.
    pub width: u32,
    pub height: u32,
    /// Frames per second (average), 0 if unknown.
    pub fps: f64,
    /// Frame count when the container declares it.
    pub frames: Option<u64>,
    pub codec: String,
    /// Clockwise rotation applied to every frame, degrees.
    pub rotation: u32,
    /// What the container's tags say of the focal length, for frames of this size (phones
    /// write one; see [`crate::ranging::focal`]).
    pub focal: Option<FocalReading>,
}

/// One decoded frame.
#[derive(Debug, Clone)]
pub struct VideoFrame {
    /// 0-based position in presentation order (failed frames count too).
    pub index: u64,
    /// Presentation time from the stream's start, milliseconds.
    pub timestamp_ms: f64,
    pub image: RgbImage,
}

/// A frame, or a frame that could not be decoded (the stream goes on after it).
#[derive(Debug, Clone)]
pub enum VideoItem {
    Frame(VideoFrame),
    Failed { index: u64, timestamp_ms: Option<f64>, error: String },
}

/// Reads a video file or stream frame by frame.
///
/// Iterating yields `Ok(item)` per frame and ends after an `Err` when the stream breaks off
/// (a truncated file, a timeout); frames decoded before the break are all delivered first.
pub struct VideoReader {
    input: Input,
    stream_index: usize,
    decoder: ff::decoder::Video,
    scaler: Option<(scaling::Context, (ff::format::Pixel, u32, u32))>,
    time_base: f64,
    start_pts: i64,
    fps: f64,
    rotation: u32,
    next_index: u64,
    packets_sent: u64,
    last_timestamp_ms: Option<f64>,
    activity: Arc<AtomicU64>,
    epoch: Instant,
    options: VideoOptions,
    source: String,
    info: VideoInfo,
    state: State,
}

#[derive(Debug, Clone, PartialEq)]
enum State {
    Reading,
    /// End of input (or a read error to report once the decoder is drained).
    Draining(Option<String>),
    Done,
}

impl VideoReader {
    /// Opens `source` (a path or URL), picking its best video stream.
    pub fn open(source: &str, options: VideoOptions) -> Result<Self> {
        super::init()?;
        let err = |detail: String| Error::Video { source_name: source.to_owned(), detail };
        let epoch = Instant::now();
        let activity = Arc::new(AtomicU64::new(0));
        let interrupt = {
            let (activity, stop, timeout) = (activity.clone(), options.stop.clone(), options.timeout);
            move || {
                let idle = epoch.elapsed().saturating_sub(Duration::from_millis(activity.load(Ordering::Relaxed)));
                stop.load(Ordering::Relaxed) || idle > timeout
            }
        };
        let is_file = !super::is_url(source);
        if is_file && !std::path::Path::new(source).is_file() {
            return Err(err("file not found".into()));
        }
        let input = ff::format::input_with_interrupt(&source, interrupt).map_err(|e| {
            if epoch.elapsed() >= options.timeout {
                err(format!("no answer within {:.0} s ({e})", options.timeout.as_secs_f64()))
            } else if matches!(e, ff::Error::InvalidData) {
                err("not a video FFmpeg can read (invalid data)".into())
            } else {
                err(format!("cannot open: {e}"))
            }
        })?;
        let stream = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| err(format!("no video stream (container {})", input.format().name())))?;
        let stream_index = stream.index();
        let params = stream.parameters();
        let codec_id = params.id();
        let codec = format!("{codec_id:?}").to_lowercase();
        if ff::decoder::find(codec_id).is_none() {
            return Err(err(format!("FFmpeg has no decoder for codec {codec}")));
        }
        let context = ff::codec::context::Context::from_parameters(params).map_err(|e| err(format!("codec {codec}: {e}")))?;
        let decoder = context.decoder().video().map_err(|e| err(format!("cannot open a decoder for codec {codec}: {e}")))?;
        let tb = stream.time_base();
        let time_base = if tb.denominator() != 0 { tb.numerator() as f64 / tb.denominator() as f64 } else { 0.0 };
        let rate = stream.avg_frame_rate();
        let fps = if rate.denominator() != 0 { rate.numerator() as f64 / rate.denominator() as f64 } else { 0.0 };
        let start_pts = if stream.start_time() == ff::ffi::AV_NOPTS_VALUE { 0 } else { stream.start_time() };
        let rotation = display_rotation(&stream);
        let frames = (stream.frames() > 0).then_some(stream.frames() as u64);
        let (w, h) = (decoder.width(), decoder.height());
        if w == 0 || h == 0 {
            return Err(err(format!("video stream has no frame size (codec {codec})")));
        }
        let (width, height) = if rotation % 180 == 90 { (h, w) } else { (w, h) };
        let tags: Vec<(String, String)> = input
            .metadata()
            .iter()
            .chain(stream.metadata().iter())
            .map(|(k, v)| (k.to_owned(), v.to_owned()))
            .collect();
        let focal = focal_from_tags(tags.iter().map(|(k, v)| (k.as_str(), v.as_str())), width, height).transpose();
        let info = VideoInfo { width, height, fps, frames, codec, rotation, focal };
        Ok(VideoReader {
            input,
            stream_index,
            decoder,
            scaler: None,
            time_base,
            start_pts,
            fps,
            rotation,
            next_index: 0,
            packets_sent: 0,
            last_timestamp_ms: None,
            activity,
            epoch,
            options,
            source: source.to_owned(),
            info,
            state: State::Reading,
        })
    }

    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    fn touch(&self) {
        self.activity.store(self.epoch.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    fn error(&self, detail: String) -> Error {
        Error::Video { source_name: self.source.clone(), detail }
    }

    /// The timestamp of a decoded frame; frames without one follow the previous at 1/fps.
    fn timestamp_ms(&mut self, frame: &AvFrame) -> f64 {
        let ts = frame.timestamp().or(frame.pts());
        let ms = match ts {
            Some(t) if self.time_base > 0.0 => (t - self.start_pts) as f64 * self.time_base * 1e3,
            _ => match self.last_timestamp_ms {
                Some(last) if self.fps > 0.0 => last + 1e3 / self.fps,
                Some(last) => last,
                None => 0.0,
            },
        };
        self.last_timestamp_ms = Some(ms);
        ms
    }

    fn to_rgb(&mut self, frame: &AvFrame) -> Result<RgbImage> {
        let key = (frame.format(), frame.width(), frame.height());
        if self.scaler.as_ref().is_none_or(|(_, k)| *k != key) {
            let ctx = scaling::Context::get(
                key.0,
                key.1,
                key.2,
                ff::format::Pixel::RGB24,
                key.1,
                key.2,
                scaling::Flags::BILINEAR,
            )
            .map_err(|e| self.error(format!("cannot convert {:?} frames to RGB: {e}", key.0)))?;
            self.scaler = Some((ctx, key));
        }
        let mut rgb = AvFrame::empty();
        let converted = match self.scaler.as_mut() {
            Some((scaler, _)) => scaler.run(frame, &mut rgb).map_err(|e| e.to_string()),
            None => Err("no scaler".to_owned()),
        };
        converted.map_err(|e| self.error(format!("colour conversion failed: {e}")))?;
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let stride = rgb.stride(0);
        let data = rgb.data(0);
        let mut pixels = Vec::with_capacity(w * h * 3);
        for row in 0..h {
            pixels.extend_from_slice(&data[row * stride..row * stride + w * 3]);
        }
        let image = RgbImage::from_raw(w as u32, h as u32, pixels).ok_or_else(|| self.error("frame buffer size".into()))?;
        Ok(match self.rotation {
            90 => imageops::rotate90(&image),
            180 => imageops::rotate180(&image),
            270 => imageops::rotate270(&image),
            _ => image,
        })
    }

    /// At end of input: whether the container promised more than was there (a cut-off file).
    fn cut_short(&self) -> Option<String> {
        // Frames still inside the decoder will come out while draining, so count packets sent.
        let expected = self.info.frames?;
        (self.packets_sent < expected)
            .then(|| format!("the file ends after {} of its {expected} frames (cut off?)", self.packets_sent))
    }

    /// The next decoded frame, if the decoder has one ready.
    fn receive(&mut self) -> Option<Result<VideoItem>> {
        let mut frame = AvFrame::empty();
        match self.decoder.receive_frame(&mut frame) {
            Ok(()) => {
                let index = self.next_index;
                self.next_index += 1;
                let timestamp_ms = self.timestamp_ms(&frame);
                Some(Ok(match self.to_rgb(&frame) {
                    Ok(image) => VideoItem::Frame(VideoFrame { index, timestamp_ms, image }),
                    Err(e) => VideoItem::Failed { index, timestamp_ms: Some(timestamp_ms), error: e.to_string() },
                }))
            }
            Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => None,
            Err(ff::Error::Eof) => {
                self.state = match std::mem::replace(&mut self.state, State::Done) {
                    State::Draining(Some(e)) => return Some(Err(self.error(e))),
                    _ => State::Done,
                };
                None
            }
            Err(e) => {
                let index = self.next_index;
                self.next_index += 1;
                Some(Ok(VideoItem::Failed { index, timestamp_ms: None, error: format!("cannot decode frame: {e}") }))
            }
        }
    }
}

impl Iterator for VideoReader {
    type Item = Result<VideoItem>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.state == State::Done {
                return None;
            }
            if let Some(item) = self.receive() {
                return Some(item);
            }
            if self.state == State::Done {
                return None;
            }
            if matches!(self.state, State::Draining(_)) {
                // receive() returned nothing without reaching EOF: keep pulling.
                continue;
            }
            self.touch();
            let mut packet = ff::Packet::empty();
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() != self.stream_index {
                        continue;
                    }
                    self.packets_sent += 1;
                    if let Err(e) = self.decoder.send_packet(&packet) {
                        if !matches!(e, ff::Error::Other { errno } if errno == ff::util::error::EAGAIN) {
                            let index = self.next_index;
                            self.next_index += 1;
                            return Some(Ok(VideoItem::Failed {
                                index,
                                timestamp_ms: None,
                                error: format!("corrupt packet: {e}"),
                            }));
                        }
                    }
                }
                Err(e) => {
                    let pending = if self.options.stop.load(Ordering::Relaxed) {
                        None
                    } else if matches!(e, ff::Error::Eof) {
                        self.cut_short()
                    } else if matches!(e, ff::Error::Exit) {
                        Some(format!("no data for {:.0} s, giving up", self.options.timeout.as_secs_f64()))
                    } else {
                        Some(format!("stream broke off after {} frames: {e}", self.next_index))
                    };
                    let _ = self.decoder.send_eof();
                    self.state = State::Draining(pending);
                }
            }
        }
    }
}

/// Clockwise degrees (0, 90, 180, 270) the display matrix asks for.
fn display_rotation(stream: &ff::format::stream::Stream) -> u32 {
    for side in stream.side_data() {
        if side.kind() == ff::codec::packet::side_data::Type::DisplayMatrix && side.data().len() >= 36 {
            // SAFETY: a display matrix is nine 32-bit integers, checked by length above.
            let angle = unsafe { ff::ffi::av_display_rotation_get(side.data().as_ptr() as *const i32) };
            if angle.is_finite() {
                let cw = (-angle).round() as i64;
                return (((cw % 360) + 360) % 360 / 90 * 90) as u32;
            }
        }
    }
    0
}
