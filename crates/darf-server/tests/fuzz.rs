//! A seeded mutation run of real JPEG, PNG and BMP frames against `POST /v1/detect` and a
//! stream: every case gets a result or a clean error, the server never falls over and its
//! memory stays bounded. 40 cases each here; `DARF_FUZZ_CASES=2000` runs longer.

mod common;

use common::{connect, kitti_png, run_stream, schema, Server};
use serde_json::Value;

/// A small deterministic generator (64-bit LCG), so a failing case can be run again.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        self.0 >> 33
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One to eight edits: bytes overwritten, the end cut off, a stretch repeated or deleted.
fn mutate(seed: &[u8], rng: &mut Lcg) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    for _ in 0..1 + rng.below(8) {
        if bytes.is_empty() {
            break;
        }
        let at = rng.below(bytes.len());
        match rng.below(7) {
            0..=3 => bytes[at] = rng.next() as u8,
            4 => bytes.truncate(at),
            5 => {
                let end = (at + 1 + rng.below(64)).min(bytes.len());
                let stretch = bytes[at..end].to_vec();
                bytes.splice(at..at, stretch);
            }
            _ => {
                let end = (at + 1 + rng.below(64)).min(bytes.len());
                bytes.drain(at..end);
            }
        }
    }
    bytes
}

/// KITTI 000003 at a quarter of its size, as PNG, JPEG and BMP, with the type each is sent as.
fn seeds() -> Vec<(Vec<u8>, &'static str)> {
    let frame = image::load_from_memory(&kitti_png("000003")).unwrap().to_rgb8();
    let small = image::imageops::resize(&frame, 620, 188, image::imageops::FilterType::Triangle);
    [(image::ImageFormat::Png, "image/png"), (image::ImageFormat::Jpeg, "image/jpeg"), (image::ImageFormat::Bmp, "image/png")]
        .into_iter()
        .map(|(format, declared)| {
            let mut out = Vec::new();
            small.write_to(&mut std::io::Cursor::new(&mut out), format).unwrap();
            (out, declared)
        })
        .collect()
}

fn cases() -> usize {
    std::env::var("DARF_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(40)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutated_frames_get_a_result_or_a_clean_error() {
    let mut server = Server::start(&[]);
    let validator = schema();
    let seeds = seeds();
    let mut rng = Lcg(0x0DA7_F00D);
    let client = reqwest::Client::new();
    let mut outcomes: std::collections::BTreeMap<String, usize> = Default::default();
    for case in 0..cases() {
        let (seed, declared) = &seeds[case % seeds.len()];
        let body = mutate(seed, &mut rng);
        let response = client
            .post(server.url("/v1/detect"))
            .header("content-type", *declared)
            .body(body.clone())
            .send()
            .await
            .unwrap_or_else(|e| panic!("case {case}: no answer ({e})"));
        let status = response.status().as_u16();
        let text = response.text().await.unwrap();
        let json: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("case {case}: not JSON ({e}): {text}"));
        match status {
            200 => assert!(validator.is_valid(&json), "case {case}: not a frame result: {json}"),
            400 | 413 | 415 => {
                let error = json["error"].as_str().unwrap_or_else(|| panic!("case {case}: {json}"));
                assert!(["bad_image", "image_too_large", "bad_request", "payload_too_large", "unsupported_media_type"].contains(&error), "case {case}: {json}");
                assert!(json["detail"].as_str().is_some_and(|d| !d.is_empty()), "case {case}: {json}");
            }
            other => panic!("case {case}: status {other}: {json}"),
        }
        *outcomes.entry(format!("{status} {}", json["error"].as_str().unwrap_or("result"))).or_default() += 1;
    }
    eprintln!("POST /v1/detect, {} mutated frames: {outcomes:?}", cases());
    assert!(server.alive(), "the server died");

    // The same kind of frames down one stream: each is answered, in order, exactly once.
    let frames: Vec<Vec<u8>> = (0..cases()).map(|i| mutate(&seeds[i % seeds.len()].0, &mut rng)).collect();
    let ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
    let report = run_stream(ws, &frames, None).await;
    report.assert_complete_and_ordered(frames.len() as u64);
    eprintln!("stream: {} results, {} errors", report.results.len(), report.errors.len());

    assert!(server.alive(), "the server died");
    let peak = server.peak_memory_mb();
    eprintln!("server peak memory {peak:.0} MB");
    assert!(peak < 1500.0, "peak memory {peak:.0} MB");
    let health = reqwest::get(server.url("/healthz")).await.unwrap();
    assert_eq!(health.status(), 200);
}
