//! Cameras the server pulls: a looped file camera runs and reports itself, survives its file
//! disappearing and coming back, streams its results to subscribers, and is removed cleanly.

mod common;
#[path = "../../../tests/support/clip_server.rs"]
mod clip_server;

use std::time::{Duration, Instant};

use clip_server::ClipServer;
use common::{connect, schema, shared, Server};
use futures_util::StreamExt;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

async fn camera(server: &Server, id: &str) -> (u16, Value) {
    camera_as(server, id, None).await
}

async fn camera_as(server: &Server, id: &str, token: Option<&str>) -> (u16, Value) {
    let mut request = reqwest::Client::new().get(server.url(&format!("/v1/cameras/{id}")));
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    let r = request.send().await.expect("GET camera");
    (r.status().as_u16(), r.json().await.unwrap_or_default())
}

/// Polls the camera until `ok` holds of its status, or panics after `within`.
async fn wait_for(server: &Server, id: &str, within: Duration, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    wait_for_as(server, id, None, within, what, ok).await
}

async fn wait_for_as(server: &Server, id: &str, token: Option<&str>, within: Duration, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + within;
    loop {
        let (_, status) = camera_as(server, id, token).await;
        if ok(&status) {
            return status;
        }
        assert!(Instant::now() < deadline, "camera {id} never {what}: {status}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_looped_file_camera_runs_survives_its_file_going_and_is_removed() {
    let server = Server::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let clip = dir.path().join("clip.mp4");
    std::fs::copy(shared().join("data/video/test_video.mp4"), &clip).unwrap();
    let client = reqwest::Client::new();
    let post = |body: Value| client.post(server.url("/v1/cameras")).json(&body).send();

    let r = post(json!({"id": "demo", "uri": clip.to_str().unwrap(), "loop": true})).await.unwrap();
    assert_eq!(r.status(), 201);
    let r = post(json!({"id": "demo", "uri": clip.to_str().unwrap()})).await.unwrap();
    assert_eq!(r.status(), 409, "the same id twice");

    // Its results reach a subscriber, in order, each a frame result of the camera.
    let mut ws = connect(&server.ws_url("/v1/cameras/demo/results"), None).await.expect("subscribe");
    let validator = schema();
    let mut frames = Vec::new();
    while frames.len() < 10 {
        let Message::Text(text) = tokio::time::timeout(Duration::from_secs(60), ws.next()).await.expect("a result").unwrap().unwrap() else { continue };
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["camera_id"], "demo", "{v}");
        if v["type"] == "result" {
            assert!(validator.is_valid(&v["result"]), "{v}");
            frames.push(v["result"]["frame"].as_u64().unwrap());
        }
    }
    assert!(frames.windows(2).all(|w| w[0] < w[1]), "{frames:?}");
    // The clip is 38 frames at 25 fps: looped, the camera runs past its end at about its rate.
    let status = wait_for(&server, "demo", Duration::from_secs(60), "looped", |s| s["frames"].as_u64() > Some(45)).await;
    assert_eq!(status["state"], "running", "{status}");
    // A rate, whatever else the machine is doing (timings belong in the benches).
    assert!(status["fps"].as_f64().unwrap() > 0.5, "{status}");
    assert!(status["timings_ms"]["total"].as_f64().is_some(), "{status}");

    // The file goes: at the end of the loop the camera says so, and keeps trying.
    std::fs::remove_file(&clip).unwrap();
    let status = wait_for(&server, "demo", Duration::from_secs(20), "noticed its file gone", |s| s["state"] == "reconnecting").await;
    assert!(status["last_error"].as_str().is_some_and(|e| e.contains("file not found")), "{status}");
    // It comes back: so does the camera.
    let before = status["frames"].as_u64().unwrap();
    std::fs::copy(shared().join("data/video/test_video.mp4"), &clip).unwrap();
    let status = wait_for(&server, "demo", Duration::from_secs(30), "resumed", |s| s["state"] == "running" && s["frames"].as_u64() > Some(before + 5)).await;
    assert!(status["reconnects"].as_u64() >= Some(1), "{status}");

    // Removed: gone from the list, its subscriber closed, the server still serving.
    let r = client.delete(server.url("/v1/cameras/demo")).send().await.unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(camera(&server, "demo").await.0, 404);
    let list: Value = reqwest::get(server.url("/v1/cameras")).await.unwrap().json().await.unwrap();
    assert_eq!(list, json!([]));
    assert_eq!(client.delete(server.url("/v1/cameras/demo")).send().await.unwrap().status(), 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sources_that_cannot_work_are_reported_not_fatal() {
    let server = Server::start(&[]);
    let client = reqwest::Client::new();
    let post = |body: Value| client.post(server.url("/v1/cameras")).json(&body).send();
    // Refused at once: a scheme the server does not pull, a bad id, a malformed body.
    for (body, detail) in [
        (json!({"id": "a", "uri": "ftp://example/cam"}), "ftp"),
        (json!({"id": "no spaces", "uri": "x.mp4"}), "camera id"),
        (json!({"id": "a"}), "uri"),
        // Pushed frames come through NATS: a single node has none.
        (json!({"id": "p", "push": true}), "--nats"),
    ] {
        let r = post(body.clone()).await.unwrap();
        assert_eq!(r.status(), 400, "{body}");
        let v: Value = r.json().await.unwrap();
        assert!(v["detail"].as_str().is_some_and(|d| d.contains(detail)), "{body}: {v}");
    }
    // Accepted, then given up on: bytes that are no video.
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mp4");
    std::fs::write(&junk, "not a video\n".repeat(100)).unwrap();
    assert_eq!(post(json!({"id": "junk", "uri": junk.to_str().unwrap()})).await.unwrap().status(), 201);
    let status = wait_for(&server, "junk", Duration::from_secs(20), "failed", |s| s["state"] == "failed").await;
    assert!(status["last_error"].as_str().is_some_and(|e| e.contains("not a video")), "{status}");
    // A stream that cannot be reached is retried.
    assert_eq!(post(json!({"id": "cam", "uri": "rtsp://127.0.0.1:9/none"})).await.unwrap().status(), 201);
    wait_for(&server, "cam", Duration::from_secs(30), "retried", |s| s["state"] == "reconnecting" && s["last_error"].is_string()).await;
    let health = reqwest::get(server.url("/healthz")).await.unwrap();
    assert_eq!(health.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_http_source_is_reconnected_after_it_goes_down_and_comes_back() {
    let server = Server::start(&[]);
    let bytes = std::sync::Arc::new(std::fs::read(shared().join("data/video/test_video.mp4")).unwrap());
    let clip = ClipServer::start(0, std::sync::Arc::clone(&bytes), None);
    let (port, uri) = (clip.port, clip.url.clone());
    let r = reqwest::Client::new().post(server.url("/v1/cameras")).json(&json!({"id": "net", "uri": uri})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let status = wait_for(&server, "net", Duration::from_secs(60), "served frames", |s| s["frames"].as_u64() >= Some(5)).await;
    eprintln!("up: {status}");
    // The source goes down: the camera says so and keeps trying.
    clip.kill();
    let status = wait_for(&server, "net", Duration::from_secs(30), "noticed the source down", |s| {
        s["state"] == "reconnecting" && s["last_error"].as_str().is_some_and(|e| !e.contains("ended"))
    })
    .await;
    eprintln!("down: {status}");
    // It comes back: the camera reads it again.
    let before = status["frames"].as_u64().unwrap();
    let clip = ClipServer::start(port, bytes, None);
    let status = wait_for(&server, "net", Duration::from_secs(60), "reconnected", |s| s["frames"].as_u64() >= Some(before + 5)).await;
    eprintln!("back: {status}");
    assert!(status["reconnects"].as_u64() >= Some(2), "{status}");
    clip.kill();
}

#[test]
fn cameras_given_at_start_run_and_a_bad_file_stops_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cameras.toml");
    let clip = shared().join("data/video/test_video.mp4");
    std::fs::write(&file, format!("[[camera]]\nid = \"demo\"\nuri = {:?}\nloop = true\n", clip.to_str().unwrap())).unwrap();
    let server = Server::start(&["--cameras", file.to_str().unwrap()]);
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let status = runtime.block_on(wait_for(&server, "demo", Duration::from_secs(30), "ran", |s| s["frames"].as_u64() >= Some(5)));
    assert_eq!(status["loop"], true);

    std::fs::write(&file, "[[camera]]\nid = \"a b\"\nuri = \"x.mp4\"\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_darf-server"))
        .arg("--models")
        .arg(shared().join("models"))
        .args(["--listen", "127.0.0.1:0", "--cameras", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cameras.toml") && err.contains("camera id"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_video_plays_every_frame_to_its_viewer_and_is_deleted_with_its_camera() {
    let server = Server::start(&["--max-upload-bytes", "4000000", "--token", "s3cret"]);
    let client = reqwest::Client::new();
    let clip = std::fs::read(shared().join("data/video/test_video.mp4")).unwrap();
    let upload = |query: &'static str, content_type: &'static str, body: Vec<u8>| {
        client.post(server.url(&format!("/v1/uploads{query}"))).bearer_auth("s3cret").header("content-type", content_type).body(body).send()
    };
    // What cannot become a camera is refused before it is one.
    let r = upload("", "text/plain", clip.clone()).await.unwrap();
    assert_eq!(r.status(), 415);
    let r = upload("", "video/mp4", b"not a video at all".repeat(100)).await.unwrap();
    assert_eq!(r.status(), 415);
    let body: Value = r.json().await.unwrap();
    assert!(body["detail"].as_str().unwrap().contains("not a video darf can play"), "{body}");
    let r = upload("", "video/mp4", vec![0; 4_000_001]).await.unwrap();
    assert_eq!(r.status(), 413);
    let r = upload("?id=bad%20id", "video/mp4", clip.clone()).await.unwrap();
    assert_eq!(r.status(), 400);
    let listed: Value = client.get(server.url("/v1/cameras")).bearer_auth("s3cret").send().await.unwrap().json().await.unwrap();
    assert_eq!(listed, json!([]), "no camera left behind by a refused upload");

    let r = upload("", "video/mp4", clip.clone()).await.unwrap();
    assert_eq!(r.status(), 201);
    let status: Value = r.json().await.unwrap();
    let id = status["id"].as_str().unwrap().to_owned();
    assert!(id.starts_with("upload-"), "uploads are numbered: {status}");
    let file = std::path::PathBuf::from(status["uri"].as_str().unwrap());
    assert!(file.exists());

    // The live feed takes the token from the query (browsers cannot set headers) and checks its rate.
    assert!(connect(&server.ws_url(&format!("/v1/cameras/{id}/live")), None).await.is_err(), "no token: refused");
    let r = client.get(server.url(&format!("/v1/cameras/{id}/live?fps=0"))).bearer_auth("s3cret").send().await.unwrap();
    assert_eq!(r.status(), 400);
    let r = client.get(server.url("/v1/cameras/nope/live")).bearer_auth("s3cret").send().await.unwrap();
    assert_eq!(r.status(), 404);
    // It waited for its viewer: every one of the 38 frames is processed, none dropped, and each
    // picture the viewer gets is the JPEG of the frame its result describes.
    let mut ws = connect(&server.ws_url(&format!("/v1/cameras/{id}/live?fps=30&access_token=s3cret")), None).await.expect("live feed");
    let mut shown = Vec::new();
    let mut pending: Option<Value> = None;
    let deadline = Instant::now() + Duration::from_secs(120);
    while shown.last() != Some(&37) {
        assert!(Instant::now() < deadline, "the feed stopped at {shown:?}");
        let Ok(Some(Ok(message))) = tokio::time::timeout(Duration::from_secs(60), ws.next()).await else { panic!("the feed ended after {shown:?}") };
        match message {
            Message::Text(text) => {
                let v: Value = serde_json::from_str(&text).unwrap();
                assert_eq!(v["type"], "frame", "{v}");
                assert!(v["view"]["fx"].as_f64().unwrap() > 100.0 && v["view"]["fx_source"] == "field-of-view", "{v}");
                pending = Some(v);
            }
            Message::Binary(jpeg) => {
                let v = pending.take().expect("a result before each picture");
                let picture = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).expect("a JPEG");
                let result = &v["frame"]["result"];
                assert_eq!((u64::from(picture.width()), u64::from(picture.height())), (result["width"].as_u64().unwrap(), result["height"].as_u64().unwrap()));
                shown.push(result["frame"].as_u64().unwrap());
            }
            _ => {}
        }
    }
    assert!(shown.windows(2).all(|w| w[0] < w[1]), "newest first, never back: {shown:?}");
    let status = wait_for_as(&server, &id, Some("s3cret"), Duration::from_secs(60), "finished", |s| s["state"] == "finished").await;
    assert_eq!((status["frames"].as_u64(), status["dropped"].as_u64()), (Some(38), Some(0)), "{status}");

    let r = client.delete(server.url(&format!("/v1/cameras/{id}"))).bearer_auth("s3cret").send().await.unwrap();
    assert_eq!(r.status(), 204);
    assert!(!file.exists(), "the uploaded file is deleted with its camera");

    // The page itself is outside the token check, and names its scripts.
    let page = client.get(server.url("/")).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(page.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    assert!(page.text().await.unwrap().contains("/viewer/app.js"));
    let script = client.get(server.url("/viewer/draw.js")).send().await.unwrap();
    assert!(script.headers()["content-type"].to_str().unwrap().starts_with("text/javascript"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_records_its_results_to_jsonl_and_mcap() {
    let server = Server::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let (jsonl, mcap) = (dir.path().join("demo.jsonl"), dir.path().join("demo.mcap"));
    let clip = shared().join("data/video/test_video.mp4");
    let client = reqwest::Client::new();
    let r = client
        .post(server.url("/v1/cameras"))
        .json(&json!({"id": "rec", "uri": clip, "jsonl": dir.path().join("no/such/dir/x.jsonl")}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400, "a file that cannot be created is refused at registration");
    let body: Value = r.json().await.unwrap();
    assert!(body["detail"].as_str().unwrap().contains("x.jsonl"), "{body}");

    let r = client.post(server.url("/v1/cameras")).json(&json!({"id": "rec", "uri": clip, "jsonl": jsonl, "mcap": mcap})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let status = wait_for(&server, "rec", Duration::from_secs(120), "finished", |s| s["state"] == "finished").await;
    let r = client.delete(server.url("/v1/cameras/rec")).send().await.unwrap();
    assert_eq!(r.status(), 204);

    // Once removed, the files are complete: one valid line per result, and a closed MCAP file.
    let validator = schema();
    let lines: Vec<Value> = std::fs::read_to_string(&jsonl).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len() as u64, status["frames"].as_u64().unwrap(), "{status}");
    // How many frames a real-time camera gets through depends on the machine's load; every one of them is recorded.
    assert!(!lines.is_empty(), "{status}");
    assert!(lines.iter().all(|l| validator.is_valid(l) && l["source"] == "camera-rec"), "{:?}", lines.first());
    assert!(lines.windows(2).all(|w| w[0]["frame"].as_u64() < w[1]["frame"].as_u64()));
    let recorded = std::fs::read(&mcap).unwrap();
    let magic = b"\x89MCAP0\r\n";
    assert!(recorded.starts_with(magic) && recorded.ends_with(magic), "{} bytes, not a finished MCAP file", recorded.len());
    assert!(recorded.len() > 20_000 * lines.len(), "a picture per frame: {} bytes for {} frames", recorded.len(), lines.len());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_with_its_own_calibration_ranges_and_is_drawn_with_it() {
    let server = Server::start(&[]);
    let client = reqwest::Client::new();
    let video = shared().join("data/video/test_video.mp4");
    // The server has no camera of its own: without one, a camera ranges by the net's metres.
    let spec = json!({ "id": "own", "uri": video, "loop": true, "camera": { "fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0, "height_m": 1.3 } });
    let r = client.post(server.url("/v1/cameras")).json(&spec).send().await.unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let mut ws = connect(&server.ws_url("/v1/cameras/own/live"), None).await.expect("live feed");
    let deadline = Instant::now() + Duration::from_secs(60);
    let v = loop {
        assert!(Instant::now() < deadline, "no frame on the live feed");
        let Ok(Some(Ok(message))) = tokio::time::timeout(Duration::from_secs(30), ws.next()).await else { panic!("the feed ended") };
        if let Message::Text(text) = message {
            break serde_json::from_str::<Value>(&text).unwrap();
        }
    };
    assert_eq!((v["view"]["fx"].as_f64(), v["view"]["cx"].as_f64()), (Some(1000.0), Some(640.0)), "drawn with its own camera: {v}");
    let method = &v["frame"]["result"]["ranging"]["method"];
    assert!(method.is_string() && method != "depth-metric", "ranged with its own camera: {method}");
    assert_eq!(client.delete(server.url("/v1/cameras/own")).send().await.unwrap().status(), 204);
}
