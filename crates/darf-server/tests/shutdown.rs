//! SIGTERM: accepted frames finish, streams get a close frame, the process exits cleanly.

mod common;

use std::time::Duration;

use common::{connect, kitti_png, to_jpeg, Server};
use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::Message;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_finishes_accepted_frames_and_closes_streams() {
    let server = Server::start(&["--stream-queue", "8"]);
    let frame = to_jpeg(&kitti_png("000019"));
    let mut ws = connect(&server.ws_url("/v1/stream?mode=lossless"), None).await.expect("connect");
    for i in 0..3 {
        ws.send(Message::Text(format!(r#"{{"id": {i}}}"#).into())).await.expect("send");
        ws.send(Message::Binary(frame.clone().into())).await.expect("send");
    }
    let url = server.url("/v1/detect");
    let png = kitti_png("000020");
    let post = tokio::spawn(async move {
        reqwest::Client::new().post(url).header("content-type", "image/png").body(png).send().await.map(|r| r.status().as_u16())
    });
    // Let the server take the frames in before the signal.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stopping = tokio::task::spawn_blocking(move || server.terminate(Duration::from_secs(60)));

    let mut results = Vec::new();
    let close = loop {
        match tokio::time::timeout(Duration::from_secs(60), ws.next()).await.expect("reply before close") {
            Some(Ok(Message::Text(t))) => {
                let v: Value = serde_json::from_str(&t).expect("JSON");
                assert_eq!(v["type"], "result", "{v}");
                results.push(v["id"].as_u64().expect("id"));
            }
            Some(Ok(Message::Close(c))) => break c,
            Some(Ok(_)) => {}
            other => panic!("stream ended without a close frame: {other:?}"),
        }
    };
    assert_eq!(results, vec![0, 1, 2], "accepted frames finish before the close frame");
    assert_eq!(close.map(|c| c.code), Some(CloseCode::Away));
    assert_eq!(post.await.expect("POST task").expect("POST answered"), 200, "an in-flight request finishes");
    let (code, stderr) = stopping.await.expect("terminate");
    assert_eq!(code, Some(0), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}
