//! A real `darf-server` process on loopback with the shared models, and real frames for it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

pub fn shared() -> PathBuf {
    std::env::var_os("DARF_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"))
}

pub fn kitti_png(stem: &str) -> Vec<u8> {
    let path = shared().join("data/kitti/image_2").join(format!("{stem}.png"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Re-encodes an image as JPEG (quality 90), the way a camera would send it.
pub fn to_jpeg(encoded: &[u8]) -> Vec<u8> {
    let image = image::load_from_memory(encoded).expect("test image decodes").to_rgb8();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&image).expect("JPEG encodes");
    out
}

/// The KITTI frames, sorted by name, as JPEG.
pub fn kitti_jpegs() -> Vec<Vec<u8>> {
    let dir = shared().join("data/kitti/image_2");
    let mut paths: Vec<PathBuf> =
        std::fs::read_dir(&dir).expect("KITTI frames").filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.retain(|p| p.extension().is_some_and(|e| e == "png"));
    paths.sort();
    paths.iter().map(|p| to_jpeg(&std::fs::read(p).expect("KITTI frame reads"))).collect()
}

/// The 38 frames of `video/test_video.mp4` as JPEG, decoded with the `ffmpeg` program when it is
/// installed; otherwise 38 KITTI frames (the 27, then the first 11 again) as JPEG.
pub fn video_jpegs() -> (Vec<Vec<u8>>, &'static str) {
    let video = shared().join("data/video/test_video.mp4");
    let dir = tempfile::tempdir().expect("temp dir");
    let status = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-nostdin", "-i"])
        .arg(&video)
        .args(["-map", "0:v:0", "-q:v", "3"])
        .arg(dir.path().join("%03d.jpg"))
        .status();
    if matches!(status, Ok(s) if s.success()) {
        let mut paths: Vec<PathBuf> =
            std::fs::read_dir(dir.path()).expect("frames dir").filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        return (paths.iter().map(|p| std::fs::read(p).expect("frame reads")).collect(), "test_video.mp4 via ffmpeg");
    }
    let kitti = kitti_jpegs();
    (kitti.iter().cycle().take(38).cloned().collect(), "KITTI frames (no ffmpeg)")
}

/// A 0×0 PNG: valid signature and chunks, zero dimensions.
pub const EMPTY_PNG: [u8; 65] = [
    0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a, 0x00, 0x00, 0x00, 0x0d, 0x49, 0x48, 0x44, 0x52, 0x00, 0x00,
    0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0x02, 0x00, 0x00, 0x00, 0xb4, 0xe9, 0xeb, 0x45, 0x00, 0x00, 0x00,
    0x08, 0x49, 0x44, 0x41, 0x54, 0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01, 0x48, 0x06, 0x89, 0xd2, 0x00,
    0x00, 0x00, 0x00, 0x49, 0x45, 0x4e, 0x44, 0xae, 0x42, 0x60, 0x82,
];

/// The address a `darf-server` announces on its standard output once its models are loaded.
pub fn announced_address(stdout: std::process::ChildStdout) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(addr) = line.strip_prefix("darf-server listening on http://") {
                let _ = tx.send(addr.to_owned());
            }
        }
    });
    rx
}

/// A `darf-server` child process, killed when dropped.
pub struct Server {
    child: Child,
    pub addr: String,
    stderr: mpsc::Receiver<String>,
}

impl Server {
    /// Starts the server on a free loopback port with the shared models and waits until it
    /// prints its address.
    pub fn start(args: &[&str]) -> Server {
        Server::start_with_env(args, &[])
    }

    pub fn start_with_env(args: &[&str], env: &[(&str, &str)]) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_darf-server"));
        command
            .arg("--models")
            .arg(shared().join("models"))
            .args(["--listen", "127.0.0.1:0"])
            .args(args)
            .env_remove("DARF_TOKEN")
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in env {
            command.env(k, v);
        }
        let mut child = command.spawn().expect("darf-server starts");
        let stdout = child.stdout.take().expect("stdout piped");
        let stderr = child.stderr.take().expect("stderr piped");
        let (err_tx, err_rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = BufReader::new(stderr).read_to_string(&mut text);
            let _ = err_tx.send(text);
        });
        let rx = announced_address(stdout);
        match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(addr) => Server { child, addr, stderr: err_rx },
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("darf-server did not start: {}", err_rx.recv_timeout(Duration::from_secs(5)).unwrap_or_default());
            }
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{path}", self.addr)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The process's peak resident memory so far (`VmHWM`), MB.
    pub fn peak_memory_mb(&self) -> f64 {
        self.memory_field_mb("VmHWM")
    }

    /// The process's resident memory now (`VmRSS`), MB.
    pub fn memory_mb(&self) -> f64 {
        self.memory_field_mb("VmRSS")
    }

    /// A `kB` field of the process's `/proc/PID/status`, MB.
    fn memory_field_mb(&self, field: &str) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).expect("/proc status");
        let line = status.lines().find(|l| l.strip_prefix(field).is_some_and(|rest| rest.starts_with(':'))).unwrap_or_else(|| panic!("{field}"));
        let kb: f64 = line.split_whitespace().nth(1).and_then(|v| v.parse().ok()).expect("a number");
        kb / 1024.0
    }

    /// Sends SIGTERM and waits for the process to exit; returns its status and stderr.
    pub fn terminate(mut self, within: Duration) -> (Option<i32>, String) {
        let status = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().expect("kill runs");
        assert!(status.success(), "kill -TERM failed");
        let deadline = Instant::now() + within;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                let err = self.stderr.recv_timeout(Duration::from_secs(5)).unwrap_or_default();
                return (status.code(), err);
            }
            assert!(Instant::now() < deadline, "darf-server did not exit within {within:?} of SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// `/metrics` as text.
    pub async fn metrics(&self) -> String {
        let r = reqwest::get(self.url("/metrics")).await.expect("GET /metrics");
        assert_eq!(r.status(), 200);
        r.text().await.expect("metrics body")
    }

    /// Whether the process is still running (it must survive every bad input).
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The value of one sample in Prometheus text, e.g. `darf_frames_total{outcome="ok",transport="http"}`.
pub fn metric(text: &str, sample: &str) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find_map(|l| l.rsplit_once(' ').filter(|(name, _)| *name == sample).and_then(|(_, v)| v.parse().ok()))
}

pub fn schema() -> jsonschema::Validator {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schema/frame.schema.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    jsonschema::validator_for(&serde_json::from_str(&text).expect("schema is JSON")).expect("schema compiles")
}

pub type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

pub async fn connect(url: &str, token: Option<&str>) -> Result<Ws, tokio_tungstenite::tungstenite::Error> {
    let mut request = url.into_client_request()?;
    if let Some(t) = token {
        request.headers_mut().insert("authorization", format!("Bearer {t}").parse().expect("header value"));
    }
    tokio_tungstenite::connect_async(request).await.map(|(ws, _)| ws)
}

/// What one stream got back, in arrival order.
#[derive(Debug, Default)]
pub struct StreamReport {
    /// Every JSON message, in order.
    pub messages: Vec<Value>,
    /// Ids of frames with a result, in order.
    pub results: Vec<u64>,
    /// Ids of frames with a per-frame error.
    pub errors: Vec<u64>,
    /// Ids reported dropped.
    pub dropped: Vec<u64>,
}

impl StreamReport {
    pub fn accounted(&self) -> usize {
        self.results.len() + self.errors.len() + self.dropped.len()
    }

    fn add(&mut self, msg: Value) {
        let id = |v: &Value| v.as_u64().unwrap_or_else(|| panic!("id is not the number sent: {v}"));
        match msg["type"].as_str() {
            Some("result") => self.results.push(id(&msg["id"])),
            Some("error") if !msg["id"].is_null() => self.errors.push(id(&msg["id"])),
            Some("dropped") => self.dropped.extend(msg["ids"].as_array().expect("ids array").iter().map(id)),
            _ => {}
        }
        self.messages.push(msg);
    }

    /// Checks: results in increasing id order, every sent id accounted for exactly once.
    pub fn assert_complete_and_ordered(&self, sent: u64) {
        assert!(self.results.windows(2).all(|w| w[0] < w[1]), "results out of order: {:?}", self.results);
        let mut all: Vec<u64> = self.results.iter().chain(&self.errors).chain(&self.dropped).copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..sent).collect::<Vec<_>>(), "ids not accounted for exactly once");
    }
}

/// Sends `frames` (each preceded by its id and a timestamp 40 ms after the last) on one stream
/// while reading replies, until every frame is accounted for; `pace` waits between sends.
pub async fn run_stream(ws: Ws, frames: &[Vec<u8>], pace: Option<Duration>) -> StreamReport {
    run_stream_with(ws, frames, pace, |i| Some(serde_json::json!({ "id": i, "timestamp_ms": 1000 + 40 * i as u64 }))).await
}

/// [`run_stream`] with `meta(i)` as the text message before frame `i` (`None`: none, so the
/// frame's id is its position).
pub async fn run_stream_with(
    ws: Ws,
    frames: &[Vec<u8>],
    pace: Option<Duration>,
    meta: impl Fn(usize) -> Option<Value> + Send + 'static,
) -> StreamReport {
    let (mut tx, mut rx) = ws.split();
    let owned: Vec<Vec<u8>> = frames.to_vec();
    let sender = tokio::spawn(async move {
        for (i, frame) in owned.into_iter().enumerate() {
            if let Some(meta) = meta(i) {
                tx.send(Message::Text(meta.to_string().into())).await.expect("send meta");
            }
            tx.send(Message::Binary(frame.into())).await.expect("send frame");
            if let Some(p) = pace {
                tokio::time::sleep(p).await;
            }
        }
        tx
    });
    let mut report = StreamReport::default();
    while report.accounted() < frames.len() {
        let msg = tokio::time::timeout(Duration::from_secs(180), rx.next())
            .await
            .expect("a reply within 180 s")
            .expect("stream open")
            .expect("stream readable");
        match msg {
            Message::Text(t) => report.add(serde_json::from_str(&t).expect("reply is JSON")),
            Message::Close(c) => panic!("closed early: {c:?} after {:?}", report.messages),
            _ => {}
        }
    }
    let tx = sender.await.expect("sender finishes");
    if let Ok(mut ws) = tx.reunite(rx) {
        let _ = ws.close(None).await;
    }
    report
}
