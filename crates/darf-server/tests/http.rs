//! `POST /v1/detect` and the other HTTP routes, against a real server with real models.

mod common;

use common::{kitti_png, metric, schema, to_jpeg, Server, EMPTY_PNG};
use serde_json::Value;

async fn post(server: &Server, query: &str, content_type: Option<&str>, body: Vec<u8>) -> (u16, Value) {
    let mut request = reqwest::Client::new().post(server.url(&format!("/v1/detect{query}"))).body(body);
    if let Some(ct) = content_type {
        request = request.header("content-type", ct);
    }
    let response = request.send().await.expect("POST /v1/detect");
    let status = response.status().as_u16();
    let text = response.text().await.expect("body");
    let json = serde_json::from_str(&text).unwrap_or_else(|e| panic!("body is not JSON ({e}): {text}"));
    (status, json)
}

fn assert_error(status: u16, body: &Value, want_status: u16, want_error: &str, detail_has: &str) {
    assert_eq!(status, want_status, "{body}");
    assert_eq!(body["error"], want_error, "{body}");
    let detail = body["detail"].as_str().unwrap_or_else(|| panic!("no detail: {body}"));
    assert!(detail.contains(detail_has), "detail {detail:?} lacks {detail_has:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kitti_frame_gets_detections_with_distances() {
    let server = Server::start(&[]);
    let validator = schema();

    let (status, body) = post(&server, "", Some("image/png"), kitti_png("000003")).await;
    assert_eq!(status, 200, "{body}");
    assert!(validator.is_valid(&body), "not a frame result: {body}");
    assert_eq!((body["width"].as_u64(), body["height"].as_u64()), (Some(1242), Some(375)));
    let dets = body["detections"].as_array().expect("detections");
    let cars: Vec<&Value> = dets.iter().filter(|d| d["class"] == "car").collect();
    assert!(!cars.is_empty(), "no car found in KITTI 000003: {body}");
    for car in &cars {
        let d = car["distance_m"].as_f64().unwrap_or_else(|| panic!("car without a distance: {car}"));
        assert!((1.0..80.0).contains(&d), "implausible distance {d} m");
    }

    // The same frame as JPEG, with the full-frame baseline and a low threshold.
    let jpeg = to_jpeg(&kitti_png("000003"));
    let (status, low) = post(&server, "?no_darf&conf=0.1", Some("image/jpeg"), jpeg.clone()).await;
    assert_eq!(status, 200, "{low}");
    assert_eq!(low["roi"]["fraction"].as_f64(), Some(1.0), "no_darf must use the whole frame: {low}");
    let (status, high) = post(&server, "?conf=0.6", Some("image/jpeg; charset=binary"), jpeg).await;
    assert_eq!(status, 200, "{high}");
    let confidences = |v: &Value| -> Vec<f64> {
        v["detections"].as_array().expect("detections").iter().map(|d| d["confidence"].as_f64().unwrap_or(0.0)).collect()
    };
    assert!(confidences(&high).iter().all(|c| *c >= 0.6), "conf=0.6 not applied: {high}");
    assert!(confidences(&low).len() > confidences(&high).len(), "conf=0.1 should find more than conf=0.6");

    let ready: Value = reqwest::get(server.url("/readyz")).await.expect("readyz").json().await.expect("json");
    assert_eq!(ready["status"], "ready");
    let config: Value = reqwest::get(server.url("/v1/config")).await.expect("config").json().await.expect("json");
    assert_eq!(config["pipeline"]["detector"]["model"], "yolov8n_dyn_fp32.onnx", "{config}");
    assert_eq!(config["pipeline"]["depth"]["preset"], "rtmonodepth", "{config}");
    assert_eq!(config["server"]["workers"], 1, "{config}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_gets_its_status_and_the_server_keeps_serving() {
    let mut server = Server::start(&["--max-body-bytes", "2000000", "--max-pixels", "1000000"]);
    let png = kitti_png("000001");
    let jpeg = to_jpeg(&png);

    let (s, b) = post(&server, "", Some("image/png"), b"definitely not an image".to_vec()).await;
    assert_error(s, &b, 400, "bad_image", "not an image");
    let (s, b) = post(&server, "", Some("image/png"), Vec::new()).await;
    assert_error(s, &b, 400, "bad_request", "empty");
    let (s, b) = post(&server, "", Some("image/jpeg"), jpeg[..jpeg.len() / 2].to_vec()).await;
    assert_error(s, &b, 400, "bad_image", "truncated JPEG");
    let (s, b) = post(&server, "", Some("image/png"), png[..png.len() / 3].to_vec()).await;
    assert_error(s, &b, 400, "bad_image", "cannot decode");
    let (s, b) = post(&server, "", Some("image/png"), EMPTY_PNG.to_vec()).await;
    assert_error(s, &b, 400, "bad_image", "dimensions");
    let (s, b) = post(&server, "", Some("text/plain"), png.clone()).await;
    assert_error(s, &b, 415, "unsupported_media_type", "text/plain");
    let (s, b) = post(&server, "", None, png.clone()).await;
    assert_error(s, &b, 415, "unsupported_media_type", "missing Content-Type");
    let (s, b) = post(&server, "", Some("image/png"), vec![0u8; 2_500_000]).await;
    assert_error(s, &b, 413, "payload_too_large", "2000000 bytes");
    // 1500×1000 is 1.5 megapixels, over --max-pixels; a flat image compresses to a few kB.
    let big = image::RgbImage::from_pixel(1500, 1000, image::Rgb([90, 90, 90]));
    let mut big_png = Vec::new();
    big.write_to(&mut std::io::Cursor::new(&mut big_png), image::ImageFormat::Png).expect("PNG encodes");
    let (s, b) = post(&server, "", Some("image/png"), big_png).await;
    assert_error(s, &b, 400, "image_too_large", "1500×1000");
    let (s, b) = post(&server, "?conf=1.5", Some("image/png"), png.clone()).await;
    assert_error(s, &b, 400, "bad_request", "conf");
    let (s, b) = post(&server, "?no_darf=perhaps", Some("image/png"), png.clone()).await;
    assert_error(s, &b, 400, "bad_request", "no_darf");
    let (s, b) = post(&server, "?colour=red", Some("image/png"), png.clone()).await;
    assert_error(s, &b, 400, "bad_request", "colour");

    let r = reqwest::get(server.url("/v1/nothing-here")).await.expect("GET");
    assert_eq!(r.status(), 404);
    let b: Value = r.json().await.expect("JSON 404");
    assert_eq!(b["error"], "not_found");
    let r = reqwest::get(server.url("/v1/detect")).await.expect("GET");
    assert_eq!(r.status(), 405);

    assert!(server.alive(), "the server died on bad input");
    let health = reqwest::get(server.url("/healthz")).await.expect("healthz");
    assert_eq!(health.status(), 200);
    let (s, b) = post(&server, "", Some("image/jpeg"), jpeg).await;
    assert_eq!(s, 200, "a good frame after the bad ones: {b}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_what_was_sent() {
    let server = Server::start(&[]);
    let png = kitti_png("000010");
    for _ in 0..3 {
        assert_eq!(post(&server, "", Some("image/png"), png.clone()).await.0, 200);
    }
    for _ in 0..2 {
        assert_eq!(post(&server, "", Some("image/png"), b"junk".to_vec()).await.0, 400);
    }
    assert_eq!(post(&server, "", Some("application/json"), png.clone()).await.0, 415);
    for _ in 0..4 {
        assert_eq!(reqwest::get(server.url("/healthz")).await.expect("healthz").status(), 200);
    }

    let text = server.metrics().await;
    let m = |sample: &str| metric(&text, sample).unwrap_or_else(|| panic!("{sample} missing from\n{text}"));
    assert_eq!(m(r#"darf_http_requests_total{route="/v1/detect",status="200"}"#), 3.0);
    assert_eq!(m(r#"darf_http_requests_total{route="/v1/detect",status="400"}"#), 2.0);
    assert_eq!(m(r#"darf_http_requests_total{route="/v1/detect",status="415"}"#), 1.0);
    assert_eq!(m(r#"darf_http_requests_total{route="/healthz",status="200"}"#), 4.0);
    assert_eq!(m(r#"darf_frames_total{outcome="ok",transport="http"}"#), 3.0);
    assert_eq!(m(r#"darf_frames_total{outcome="error",transport="http"}"#), 2.0);
    // The two junk bodies waited in the queue but never decoded.
    for stage in ["queue", "decode", "depth", "darf", "detect", "ranging", "total"] {
        let want = if stage == "queue" { 5.0 } else { 3.0 };
        assert_eq!(m(&format!(r#"darf_stage_seconds_count{{stage="{stage}"}}"#)), want, "stage {stage}");
    }
    assert!(m(r#"darf_stage_seconds_sum{stage="depth"}"#) > 0.0);
    assert_eq!(m("darf_queue_depth"), 0.0);
    assert_eq!(m("darf_active_streams"), 0.0);
    assert_eq!(m("darf_frames_dropped_total"), 0.0);
    assert_eq!(m("darf_workers_up"), 1.0);
    assert!(m("process_resident_memory_bytes") > 10e6);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_guards_every_v1_route() {
    let server = Server::start_with_env(&[], &[("DARF_TOKEN", "s3cret")]);
    let client = reqwest::Client::new();
    let png = kitti_png("000003");

    let r = client.post(server.url("/v1/detect")).header("content-type", "image/png").body(png.clone()).send().await.expect("POST");
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers().get("www-authenticate").and_then(|v| v.to_str().ok()), Some("Bearer"));
    let b: Value = r.json().await.expect("JSON");
    assert_eq!(b["error"], "unauthorized");
    let r = client
        .post(server.url("/v1/detect"))
        .bearer_auth("wrong")
        .header("content-type", "image/png")
        .body(png.clone())
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 401);
    assert_eq!(client.get(server.url("/v1/config")).send().await.expect("GET").status(), 401);
    match common::connect(&server.ws_url("/v1/stream"), None).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => assert_eq!(response.status(), 401),
        other => panic!("stream without token must be refused with 401, got {:?}", other.map(|_| "a socket")),
    }

    let r = client.post(server.url("/v1/detect")).bearer_auth("s3cret").header("content-type", "image/png").body(png.clone()).send().await.expect("POST");
    assert_eq!(r.status(), 200);
    // The scheme is case-insensitive (RFC 7235).
    for scheme in ["bearer", "BEARER"] {
        let r = client
            .post(server.url("/v1/detect"))
            .header("authorization", format!("{scheme} s3cret"))
            .header("content-type", "image/png")
            .body(png.clone())
            .send()
            .await
            .expect("POST");
        assert_eq!(r.status(), 200, "scheme {scheme}");
    }
    assert_eq!(client.get(server.url("/v1/config")).bearer_auth("s3cret").send().await.expect("GET").status(), 200);
    let ws = common::connect(&server.ws_url("/v1/stream"), Some("s3cret")).await.expect("stream with token");
    drop(ws);
    // Probes stay open for orchestrators.
    assert_eq!(client.get(server.url("/healthz")).send().await.expect("GET").status(), 200);
    assert_eq!(client.get(server.url("/readyz")).send().await.expect("GET").status(), 200);
    assert_eq!(client.get(server.url("/metrics")).send().await.expect("GET").status(), 200);
}

#[test]
fn openapi_describes_every_route_and_error_code() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.yaml");
    let text = std::fs::read_to_string(&path).expect("openapi.yaml");
    for route in ["/v1/detect", "/v1/stream", "/v1/config", "/v1/cameras", "/v1/cameras/{id}", "/v1/cameras/{id}/results", "/v1/cameras/{id}/live", "/v1/uploads", "/", "/healthz", "/readyz", "/metrics"] {
        assert!(text.lines().any(|l| l == format!("  {route}:")), "{route} missing from openapi.yaml");
    }
    let server_source =
        [include_str!("../src/http.rs"), include_str!("../src/stream.rs"), include_str!("../src/error.rs"), include_str!("../src/cameras.rs"), include_str!("../src/live.rs"), include_str!("../src/uploads.rs")]
            .concat();
    let codes = text.lines().skip_while(|l| !l.trim_start().starts_with("enum: [bad_request")).take(2).collect::<String>();
    for code in [
        "bad_request", "bad_image", "image_too_large", "payload_too_large", "unsupported_media_type", "unauthorized", "timeout",
        "busy", "shutting_down", "not_ready", "not_found", "method_not_allowed", "not_websocket", "internal", "bad_message",
        "conflict",
    ] {
        assert!(server_source.contains(&format!("\"{code}\"")), "{code} is documented but the server never sends it");
        assert!(codes.contains(code), "error code {code} missing from openapi.yaml's Error enum");
    }
}

#[test]
fn an_empty_token_is_refused_at_start() {
    // `--token "$TOKEN"` with the variable unset must not run the server open.
    for args in [&["--token", ""][..], &["--token", "  "][..]] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_darf-server"))
            .arg("--models")
            .arg(common::shared().join("models"))
            .args(["--listen", "127.0.0.1:0"])
            .args(args)
            .env_remove("DARF_TOKEN")
            .output()
            .expect("darf-server runs");
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--token") && err.contains("empty"), "{err}");
    }
}

/// The head of the first response on a raw connection after sending `request`.
async fn raw_response_head(server: &Server, request: &[u8]) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut socket = tokio::net::TcpStream::connect(&server.addr).await.expect("connect");
    socket.write_all(request).await.expect("send");
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(std::time::Duration::from_secs(5), socket.read(&mut buf))
        .await
        .expect("an answer within 5 s, not a wait for the body")
        .expect("read");
    String::from_utf8_lossy(&buf[..n]).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bombs_mislabelled_bodies_and_huge_declarations_are_refused_up_front() {
    // Default limits: the defaults must be safe without flags.
    let mut server = Server::start(&[]);
    let (s, b) = post(&server, "", Some("image/png"), kitti_png("000001")).await;
    assert_eq!(s, 200, "{b}");
    let before = server.peak_memory_mb();

    // An 8000×8000 PNG compresses to a few hundred kB and is within --max-pixels, but decoding
    // it would take over 380 MB: refused from its header, the memory never taken.
    let bomb = image::RgbImage::from_pixel(8000, 8000, image::Rgb([90, 90, 90]));
    let mut bomb_png = Vec::new();
    bomb.write_to(&mut std::io::Cursor::new(&mut bomb_png), image::ImageFormat::Png).expect("PNG encodes");
    drop(bomb);
    assert!(bomb_png.len() < 16 * 1024 * 1024);
    let (s, b) = post(&server, "", Some("image/png"), bomb_png).await;
    assert_error(s, &b, 400, "image_too_large", "--max-decode-bytes");
    let grown_mb = server.peak_memory_mb() - before;
    eprintln!("peak memory grew {grown_mb:.0} MB on the bomb");
    assert!(grown_mb < 64.0, "the bomb was decoded: peak memory grew {grown_mb:.0} MB");

    // A BMP declared as PNG: the declared type must match the bytes.
    let mut bmp = Vec::new();
    image::RgbImage::from_pixel(64, 48, image::Rgb([1, 2, 3]))
        .write_to(&mut std::io::Cursor::new(&mut bmp), image::ImageFormat::Bmp)
        .expect("BMP encodes");
    let (s, b) = post(&server, "", Some("image/png"), bmp.clone()).await;
    assert_error(s, &b, 415, "unsupported_media_type", "the body is image/bmp");
    let (s, b) = post(&server, "", Some("image/jpeg"), kitti_png("000001")).await;
    assert_error(s, &b, 415, "unsupported_media_type", "says image/jpeg but the body is image/png");

    // 17 MiB announced with `Expect: 100-continue`: 413 straight away, no `100 Continue`.
    let head = raw_response_head(
        &server,
        b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\nContent-Length: 17825792\r\nExpect: 100-continue\r\n\r\n",
    )
    .await;
    assert!(head.starts_with("HTTP/1.1 413"), "{head}");
    // An absurd Content-Length is not waited on.
    let head = raw_response_head(
        &server,
        b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\nContent-Length: 99999999999\r\n\r\n\x89PNG",
    )
    .await;
    assert!(head.starts_with("HTTP/1.1 413"), "{head}");
    // Within the limit, `Expect: 100-continue` is answered with 100 and the frame is served.
    let png = kitti_png("000001");
    let r = reqwest::Client::new()
        .post(server.url("/v1/detect"))
        .header("content-type", "image/png")
        .header("expect", "100-continue")
        .body(png)
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 200);

    assert!(server.alive());
}
