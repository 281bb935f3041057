//! A file served over HTTP with byte ranges, as FFmpeg reads an MP4 from a URL: the stream
//! source of the CLI's and the server's tests. Included by path where needed.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Serves one file at `url` until killed or dropped (connections already open carry on).
pub struct ClipServer {
    pub url: String,
    pub port: u16,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ClipServer {
    /// Serves `bytes` on loopback `port` (0: a free one). After `stall_after` bytes of a
    /// response it stops sending but keeps the connection open for a minute.
    pub fn start(port: u16, bytes: Arc<Vec<u8>>, stall_after: Option<usize>) -> ClipServer {
        let listener = TcpListener::bind(("127.0.0.1", port)).expect("the clip's port");
        listener.set_nonblocking(true).expect("a non-blocking listener");
        let port = listener.local_addr().expect("an address").port();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            while !flag.load(Ordering::SeqCst) {
                let Ok((stream, _)) = listener.accept() else {
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                };
                let bytes = Arc::clone(&bytes);
                std::thread::spawn(move || respond(stream, &bytes, stall_after));
            }
        });
        ClipServer { url: format!("http://127.0.0.1:{port}/clip.mp4"), port, stop, thread: Some(thread) }
    }

    /// Stops accepting connections and closes the port.
    pub fn kill(mut self) {
        self.shut();
    }

    fn shut(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl Drop for ClipServer {
    fn drop(&mut self) {
        self.shut();
    }
}

fn respond(stream: std::net::TcpStream, bytes: &[u8], stall_after: Option<usize>) {
    let _ = stream.set_nonblocking(false);
    let Ok(clone) = stream.try_clone() else { return };
    let mut reader = BufReader::new(clone);
    let mut start = 0usize;
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).unwrap_or(0) == 0 || line == "\r\n" {
            break;
        }
        if let Some(range) = line.to_ascii_lowercase().strip_prefix("range: bytes=") {
            start = range.trim().split('-').next().and_then(|s| s.parse().ok()).unwrap_or(0);
        }
    }
    let start = start.min(bytes.len());
    let body = &bytes[start..];
    let status = if start > 0 { "206 Partial Content" } else { "200 OK" };
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: video/mp4\r\nAccept-Ranges: bytes\r\nContent-Length: {}\r\nContent-Range: bytes {start}-{}/{}\r\nConnection: close\r\n\r\n",
        body.len(),
        bytes.len().saturating_sub(1),
        bytes.len()
    );
    let mut stream = stream;
    let _ = stream.write_all(head.as_bytes());
    match stall_after {
        Some(n) => {
            let _ = stream.write_all(&body[..n.min(body.len())]);
            let _ = stream.flush();
            std::thread::sleep(Duration::from_secs(60));
        }
        None => {
            let _ = stream.write_all(body);
        }
    }
    let mut rest = Vec::new();
    let _ = reader.read_to_end(&mut rest);
}
