//! Connections that hold the server without sending, floods past the connection limit, and
//! WebSocket protocol abuse, against the real binary on loopback.

mod common;

use std::time::{Duration, Instant};

use common::Server;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Reads until the server closes the connection; how long that took, or `None` past `limit`.
async fn closed_within(socket: &mut TcpStream, limit: Duration) -> Option<Duration> {
    let start = Instant::now();
    let mut buf = [0u8; 1024];
    loop {
        match tokio::time::timeout(limit.saturating_sub(start.elapsed()), socket.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed()),
            Ok(Ok(_)) => {}
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_idle_connections_are_cut_and_a_flood_gets_503() {
    let server = Server::start(&["--header-timeout", "1", "--max-connections", "8"]);

    // Headers a byte at a time: cut at the header deadline, however steadily the bytes come.
    let mut slow = TcpStream::connect(&server.addr).await.unwrap();
    let started = Instant::now();
    for b in b"GET /healthz HTTP/1.1\r\nHost: x\r\n" {
        if slow.write_all(&[*b]).await.is_err() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let cut = closed_within(&mut slow, Duration::from_secs(5)).await.map(|_| started.elapsed());
    assert!(cut.is_some_and(|d| d < Duration::from_secs(4)), "slow headers were not cut: {cut:?}");

    // A connection that sends nothing, and a keep-alive one after its answer, are cut too.
    let mut idle = TcpStream::connect(&server.addr).await.unwrap();
    let cut = closed_within(&mut idle, Duration::from_secs(5)).await;
    assert!(cut.is_some_and(|d| d < Duration::from_secs(3)), "an idle connection stayed open: {cut:?}");
    let mut kept = TcpStream::connect(&server.addr).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut buf = [0u8; 1024];
    let n = kept.read(&mut buf).await.unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));
    let cut = closed_within(&mut kept, Duration::from_secs(5)).await;
    assert!(cut.is_some_and(|d| d < Duration::from_secs(3)), "an idle keep-alive connection stayed open: {cut:?}");

    // Eight connections hold every place: the ninth is told so at once, not left waiting.
    let mut holders = Vec::new();
    for _ in 0..8 {
        holders.push(TcpStream::connect(&server.addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut ninth = TcpStream::connect(&server.addr).await.unwrap();
    ninth.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut answer = String::new();
    tokio::time::timeout(Duration::from_secs(3), ninth.read_to_string(&mut answer)).await.expect("an answer").unwrap();
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(answer.contains(r#""error":"busy""#) && answer.contains("--max-connections"), "{answer}");

    // Once the header deadline has cut the idle holders, the server answers again.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let health = reqwest::get(server.url("/healthz")).await.expect("healthz");
    assert_eq!(health.status(), 200);
    drop(holders);
}

/// Opens a WebSocket on `/v1/stream` by hand, so that the frames sent can break the protocol.
async fn raw_stream(server: &Server) -> TcpStream {
    let mut socket = TcpStream::connect(&server.addr).await.unwrap();
    socket
        .write_all(
            b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
              Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        )
        .await
        .unwrap();
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        socket.read_exact(&mut byte).await.unwrap();
        head.push(byte[0]);
    }
    assert!(head.starts_with(b"HTTP/1.1 101"), "{}", String::from_utf8_lossy(&head));
    socket
}

/// The close code of the server's close frame, or `None` if the connection ends without one.
async fn close_code(socket: &mut TcpStream) -> Option<u16> {
    let mut data = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(Duration::from_secs(5), socket.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => data.extend_from_slice(&buf[..n]),
            _ => break,
        }
        // Server frames are unmasked; skip any before the close frame.
        let mut at = 0;
        while at + 2 <= data.len() {
            let (opcode, len) = (data[at] & 0x0f, usize::from(data[at + 1] & 0x7f));
            let (start, len) = match len {
                126 if at + 4 <= data.len() => (at + 4, usize::from(u16::from_be_bytes([data[at + 2], data[at + 3]]))),
                126 | 127 => break,
                n => (at + 2, n),
            };
            if start + len > data.len() {
                break;
            }
            if opcode == 0x8 && len >= 2 {
                return Some(u16::from_be_bytes([data[start], data[start + 1]]));
            }
            at = start + len;
        }
    }
    None
}

/// A client frame: `first` byte (FIN, RSV, opcode), payload masked with a fixed key.
fn client_frame(first: u8, payload: &[u8]) -> Vec<u8> {
    let key = [0x12, 0x34, 0x56, 0x78];
    let mut frame = vec![first];
    match payload.len() {
        n if n < 126 => frame.push(0x80 | n as u8),
        n => {
            frame.push(0x80 | 126);
            frame.extend_from_slice(&(n as u16).to_be_bytes());
        }
    }
    frame.extend_from_slice(&key);
    frame.extend(payload.iter().enumerate().map(|(i, b)| b ^ key[i % 4]));
    frame
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_abuse_gets_the_close_code_rfc_6455_names() {
    let server = Server::start(&["--max-body-bytes", "1000", "--stream-idle-timeout", "1"]);
    let mut huge_header = vec![0x82, 0xff, 0x7f, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff];
    huge_header.extend_from_slice(&[1, 2, 3, 4]);
    let cases: Vec<(&str, Vec<u8>, u16)> = vec![
        ("a message over --max-body-bytes", client_frame(0x82, &[7u8; 2000]), 1009),
        ("a frame header claiming 2^63-1 bytes", huge_header, 1009),
        ("an unmasked frame", vec![0x82, 0x01, 0x00], 1002),
        ("a reserved opcode", client_frame(0x83, b""), 1002),
        ("RSV1 without an extension", client_frame(0xc2, b"x"), 1002),
        ("a text message that is not UTF-8", client_frame(0x81, &[0xc3, 0x28]), 1007),
    ];
    for (what, bytes, want) in cases {
        let mut socket = raw_stream(&server).await;
        socket.write_all(&bytes).await.unwrap();
        assert_eq!(close_code(&mut socket).await, Some(want), "{what}");
    }
    // A stream the client opens and then never uses is closed as going away.
    let mut socket = raw_stream(&server).await;
    assert_eq!(close_code(&mut socket).await, Some(1001), "an idle stream");

    let health = reqwest::get(server.url("/healthz")).await.expect("healthz");
    assert_eq!(health.status(), 200);
}

/// Starts `darf-server` on a port chosen here (so it can be reached before it says it is
/// listening), under a shell's `ulimit -n` when given; a receiver that fires once it listens.
fn spawn(args: &[&str], open_files: Option<u32>) -> (std::process::Child, String, std::sync::mpsc::Receiver<String>) {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let models = common::shared().join("models");
    let mut command = std::process::Command::new("sh");
    let limit = open_files.map_or(String::new(), |n| format!("ulimit -n {n} && "));
    command.arg("-c").arg(format!("{limit}exec \"$0\" \"$@\"")).arg(env!("CARGO_BIN_EXE_darf-server"));
    command.arg("--models").arg(models).args(["--listen", &addr]).args(args);
    let mut child = command
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let listening = common::announced_address(child.stdout.take().unwrap());
    (child, addr, listening)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn while_the_models_load_connections_are_answered_not_left_in_the_backlog() {
    let (mut child, addr, listening) = spawn(&["--workers", "4", "--threads", "1"], None);
    let client = reqwest::Client::builder().timeout(Duration::from_secs(2)).build().unwrap();
    let (mut loading, mut health) = (0, 0);
    let deadline = Instant::now() + Duration::from_secs(120);
    while listening.try_recv().is_err() && Instant::now() < deadline {
        if let Ok(r) = client.get(format!("http://{addr}/readyz")).send().await {
            let status = r.status().as_u16();
            let body: serde_json::Value = r.json().await.unwrap_or_default();
            if status == 503 && body["error"] == "not_ready" && body["detail"].as_str().is_some_and(|d| d.contains("loading")) {
                loading += 1;
                let h = client.get(format!("http://{addr}/healthz")).send().await.expect("healthz while loading");
                health += usize::from(h.status() == 200);
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(loading > 0 && health > 0, "no answer while loading ({loading} not_ready, {health} healthz)");
    // Then it serves.
    let r = client.get(format!("http://{addr}/readyz")).send().await.expect("readyz");
    assert_eq!(r.status(), 200);
    let _ = child.kill();
    let _ = child.wait();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_a_low_open_file_limit_idle_sockets_cannot_silence_the_server() {
    // 64 file descriptors: by default the server then takes 32 connections, so 60 idle sockets
    // leave it descriptors to answer with (with 256 it would sit out of descriptors until the
    // header deadline cut them).
    let (mut child, addr, listening) = spawn(&["--header-timeout", "4"], Some(64));
    listening.recv_timeout(Duration::from_secs(120)).expect("the server starts under ulimit -n 64");
    let mut idle = Vec::new();
    for _ in 0..60 {
        if let Ok(s) = TcpStream::connect(&addr).await {
            idle.push(s);
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let client = reqwest::Client::builder().timeout(Duration::from_secs(2)).build().unwrap();
    let r = client.get(format!("http://{addr}/healthz")).send().await.expect("an answer, not a timeout");
    let status = r.status().as_u16();
    let body = r.text().await.unwrap_or_default();
    assert!(status == 200 || (status == 503 && body.contains("--max-connections")), "{status} {body}");
    // Once the header deadline has cut the idle sockets, it is healthy again.
    tokio::time::sleep(Duration::from_millis(4500)).await;
    let r = client.get(format!("http://{addr}/healthz")).send().await.expect("healthz");
    assert_eq!(r.status(), 200);
    drop(idle);
    let _ = child.kill();
    let _ = child.wait();
}
