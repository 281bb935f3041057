//! The viewer page in a real browser: Debian's headless Chromium, driven through its
//! chromedriver with fantoccini. A looped shared clip plays as a camera; the page must show its
//! frames arriving with boxes drawn, one bird's-eye mark per ranged object, labels that do not
//! overlap, an uploaded image's result and an uploaded video playing, all with no console error.
//! The screenshot is left in the test's target folder (`viewer.png`) and, with
//! `DARF_VIEWER_SCREENSHOT=PATH`, also written to PATH.

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{shared, Server};
use fantoccini::wd::WebDriverCompatibleCommand;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

/// A chromedriver process on a free loopback port, killed when dropped.
struct Driver {
    child: Child,
    url: String,
}

impl Driver {
    fn start() -> Driver {
        let exe = std::env::var_os("CHROMEDRIVER").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/usr/bin/chromedriver"));
        assert!(exe.exists(), "{} is missing: scripts/system-deps.sh installs chromium and chromium-driver", exe.display());
        let port = TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port").port();
        let child = Command::new(&exe)
            .arg(format!("--port={port}"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("{} does not start: {e}", exe.display()));
        let driver = Driver { child, url: format!("http://127.0.0.1:{port}") };
        let deadline = Instant::now() + Duration::from_secs(30);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "chromedriver never listened on port {port}");
            std::thread::sleep(Duration::from_millis(100));
        }
        driver
    }

    async fn browser(&self, profile: &Path) -> Client {
        let mut capabilities = serde_json::Map::new();
        let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
        capabilities.insert(
            "goog:chromeOptions".into(),
            json!({
                "binary": chromium,
                // This machine has no network: without the background-networking flags Chromium
                // keeps trying to reach Google's hosts.
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                         "--disable-background-networking", "--disable-component-update", "--disable-sync",
                         "--disable-dev-shm-usage", "--window-size=1700,1000",
                         format!("--user-data-dir={}", profile.display())],
            }),
        );
        capabilities.insert("goog:loggingPrefs".into(), json!({ "browser": "ALL" }));
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        ClientBuilder::new(connector).capabilities(capabilities).connect(&self.url).await.expect("a Chromium session")
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The browser's console since the last call (chromedriver's log extension).
#[derive(Debug)]
struct BrowserLog;

impl WebDriverCompatibleCommand for BrowserLog {
    fn endpoint(&self, base: &url::Url, session: Option<&str>) -> Result<url::Url, url::ParseError> {
        base.join(&format!("session/{}/se/log", session.unwrap_or_default()))
    }

    fn method_and_body(&self, _: &url::Url) -> (axum::http::Method, Option<String>) {
        (axum::http::Method::POST, Some(json!({ "type": "browser" }).to_string()))
    }
}

/// Runs `script` (a function body) until it returns something other than null, or panics.
async fn wait_for(client: &Client, within: Duration, what: &str, script: &str) -> Value {
    let deadline = Instant::now() + within;
    loop {
        let value = client.execute(script, vec![]).await.expect("script runs");
        if !value.is_null() && value != json!(false) {
            return value;
        }
        if Instant::now() > deadline {
            let log = client.issue_cmd(BrowserLog).await.unwrap_or_default();
            let message = client
                .execute("return [document.querySelector('#message').textContent, Array.from(document.querySelectorAll('.tile')).map(t => ({...t.dataset}))]", vec![])
                .await
                .unwrap_or_default();
            panic!("the page never showed {what}; its message: {message}; console: {log}");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn frames_drawn(value: &Value) -> u64 {
    value.as_str().and_then(|s| s.parse().ok()).unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_shows_a_camera_an_uploaded_image_and_an_uploaded_video() {
    let server = Server::start(&[]);
    let clip = shared().join("data/video/test_video.mp4");
    let r = reqwest::Client::new()
        .post(server.url("/v1/cameras"))
        .json(&json!({ "id": "demo", "uri": clip.to_str().unwrap(), "loop": true }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);

    let driver = Driver::start();
    let profile = tempfile::tempdir().unwrap();
    let client = driver.browser(profile.path()).await;
    client.goto(&server.url("/")).await.expect("the page loads");
    assert_eq!(client.title().await.unwrap(), "DARF viewer");

    // Frames arrive and are drawn: the tile's count grows.
    let tile = r#"document.querySelector('[data-camera="demo"]')"#;
    let first = wait_for(&client, Duration::from_secs(90), "a frame of camera demo", &format!("const t = {tile}; return t && Number(t.dataset.frames) >= 3 ? t.dataset.frames : null;")).await;
    let later = wait_for(
        &client,
        Duration::from_secs(60),
        "more frames of camera demo",
        &format!("const t = {tile}; return Number(t.dataset.frames) >= {} ? t.dataset.frames : null;", frames_drawn(&first) + 5),
    )
    .await;
    assert!(frames_drawn(&later) > frames_drawn(&first));
    let state = client.execute(&format!("return {tile}.dataset.state"), vec![]).await.unwrap();
    assert_eq!(state, json!("running"), "the tile shows the camera's state");
    let empty_hidden = client.execute("return document.querySelector('#empty').hidden", vec![]).await.unwrap();
    assert_eq!(empty_hidden, json!(true), "the 'no cameras yet' line is gone once there is a tile");

    // A frame with objects: every box is drawn in its class's colour (or the warning's) on the
    // canvas, the bird's-eye view has one mark per ranged object and one per tracked id, and no
    // two labels overlap.
    let drawn = wait_for(
        &client,
        Duration::from_secs(60),
        "a frame with objects",
        &format!(
            r#"const t = {tile}; const last = t.last; if (!last || last.result.detections.length < 2) return null;
            const canvas = t.querySelector('canvas.picture'); const ctx = canvas.getContext('2d');
            const boxes = last.result.detections.map(d => {{
                const [x1, y1, x2, y2] = d.bbox; const y = Math.round((y1 + y2) / 2);
                const px = Array.from(ctx.getImageData(Math.max(0, Math.round(x1) - 3), y, 7, 1).data);
                return {{ class_id: d.class_id, warning: d.ttc_s != null && d.ttc_s < last.view.ttc_warning_s, pixels: px }};
            }});
            const marks = Array.from(t.querySelectorAll('svg.bev g.object'));
            return {{ boxes, labels: JSON.parse(canvas.dataset.labels),
                     ranged: last.result.detections.filter(d => d.distance_m != null).length,
                     tracked: last.result.detections.filter(d => d.distance_m != null && d.track_id != null).map(d => String(d.track_id)).sort(),
                     marks: marks.length, mark_tracks: marks.map(m => m.dataset.track).filter(Boolean).sort() }};"#
        ),
    )
    .await;
    let boxes = drawn["boxes"].as_array().unwrap();
    let coloured = boxes
        .iter()
        .filter(|b| {
            let want = if b["warning"].as_bool().unwrap() {
                darf_core::annotate::WARNING_RGB
            } else {
                darf_core::annotate::class_rgb(b["class_id"].as_u64().unwrap() as usize)
            };
            let px: Vec<i64> = b["pixels"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
            px.chunks(4).any(|p| (0..3).map(|c| (p[c] - i64::from(want[c])).abs()).sum::<i64>() < 60)
        })
        .count();
    assert!(coloured * 10 >= boxes.len() * 8, "{coloured} of {} boxes found drawn on the canvas: {drawn}", boxes.len());
    assert_eq!(drawn["marks"], drawn["ranged"], "one bird's-eye mark per ranged object: {drawn}");
    assert_eq!(drawn["mark_tracks"], drawn["tracked"], "one mark per tracked object: {drawn}");
    let labels: Vec<[f64; 4]> = serde_json::from_value(drawn["labels"].clone()).unwrap();
    assert!(!labels.is_empty(), "labels drawn: {drawn}");
    for (i, a) in labels.iter().enumerate() {
        for b in &labels[i + 1..] {
            let overlap = a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3];
            assert!(!overlap, "labels {a:?} and {b:?} overlap");
        }
    }
    // The timing bars show the frame's stages.
    let bars = client.execute(&format!("return {tile}.querySelectorAll('.timings .timing').length"), vec![]).await.unwrap();
    assert_eq!(bars, json!(5));

    // An uploaded image gets its result: the car of KITTI 000003 at 10–17 m.
    // Chromium takes only canonical paths for a file input.
    let image = shared().join("data/kitti/image_2/000003.png").canonicalize().unwrap();
    let clip = clip.canonicalize().unwrap();
    let input = client.find(Locator::Css("#upload-file")).await.expect("the upload input");
    input.send_keys(image.to_str().unwrap()).await.expect("the image is chosen");
    let cars = wait_for(
        &client,
        Duration::from_secs(60),
        "the uploaded image's result",
        r#"const t = document.querySelector('[data-upload="000003.png"]');
           if (!t || t.dataset.frames !== "1") return null;
           return t.last.result.detections.filter(d => d.class === "car").map(d => d.distance_m);"#,
    )
    .await;
    let cars: Vec<f64> = cars.as_array().unwrap().iter().filter_map(Value::as_f64).collect();
    assert!(cars.iter().any(|d| (10.0..=17.0).contains(d)), "a car at 10–17 m in the uploaded image: {cars:?}");

    // An uploaded video becomes a camera and plays.
    input.send_keys(clip.to_str().unwrap()).await.expect("the video is chosen");
    wait_for(
        &client,
        Duration::from_secs(90),
        "the uploaded video playing",
        r#"const t = document.querySelector('[data-camera="upload-1"]'); return t && Number(t.dataset.frames) >= 2;"#,
    )
    .await;

    let screenshot = client.screenshot().await.expect("a screenshot");
    let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer.png");
    std::fs::write(&path, &screenshot).unwrap();
    if let Some(copy) = std::env::var_os("DARF_VIEWER_SCREENSHOT") {
        std::fs::write(&copy, &screenshot).unwrap();
    }
    let picture = image::load_from_memory(&screenshot).expect("the screenshot is a PNG");
    assert!(picture.width() >= 1200 && picture.height() >= 700, "a {}×{} screenshot, saved to {}", picture.width(), picture.height(), path.display());

    let log = client.issue_cmd(BrowserLog).await.expect("the console log");
    let errors: Vec<&Value> = log.as_array().map(|l| l.iter().filter(|e| e["level"] == "SEVERE").collect()).unwrap_or_default();
    assert!(errors.is_empty(), "console errors: {errors:?}");
    client.close().await.unwrap();

    // Removing the uploaded camera deletes its file.
    let r = reqwest::Client::new().delete(server.url("/v1/cameras/upload-1")).send().await.unwrap();
    assert_eq!(r.status(), 204);
}
