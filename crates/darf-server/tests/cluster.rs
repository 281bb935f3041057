//! Three darf-server nodes on a real NATS JetStream server (Debian's `nats-server`) on
//! loopback: cameras balanced by lease, taken over when a node is killed, handed over at once
//! when one is stopped, and carried on when the NATS server restarts.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{shared, Server};
use futures_util::StreamExt;
use serde_json::Value;

/// A `nats-server -js` child on `port`, its store in `dir`; killed when dropped.
struct Nats(Child);

impl Nats {
    fn start(port: u16, dir: &Path) -> Nats {
        let child = Command::new("nats-server")
            .args(["-js", "-a", "127.0.0.1", "-p", &port.to_string(), "-sd"])
            .arg(dir)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("nats-server starts (scripts/system-deps.sh installs it)");
        let deadline = Instant::now() + Duration::from_secs(10);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "nats-server did not listen on {port}");
            std::thread::sleep(Duration::from_millis(50));
        }
        Nats(child)
    }
}

impl Drop for Nats {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Each result received: camera, node, lease, frame, when, and its size in bytes.
#[derive(Debug, Clone)]
struct Seen {
    camera: String,
    node: String,
    lease: u64,
    frame: u64,
    at: Instant,
    bytes: usize,
}

/// Camera id → owning node, as `GET /v1/cameras` on `server` reports them.
async fn owners(http: &reqwest::Client, server: &Server) -> BTreeMap<String, String> {
    let Ok(response) = http.get(server.url("/v1/cameras")).send().await else { return BTreeMap::new() };
    let list: Vec<Value> = response.json().await.unwrap_or_default();
    list.iter()
        .filter(|c| c["node"].is_string())
        .map(|c| (c["id"].as_str().unwrap().to_owned(), c["node"].as_str().unwrap().to_owned()))
        .collect()
}

fn per_node(owners: &BTreeMap<String, String>) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for node in owners.values() {
        *counts.entry(node.clone()).or_insert(0) += 1;
    }
    counts
}

/// Polls until `done` holds for the owners `server` reports, or panics after `within`.
async fn wait_owners(http: &reqwest::Client, server: &Server, within: Duration, what: &str, done: impl Fn(&BTreeMap<String, String>) -> bool) -> BTreeMap<String, String> {
    let deadline = Instant::now() + within;
    loop {
        let o = owners(http, server).await;
        if done(&o) {
            return o;
        }
        assert!(Instant::now() < deadline, "{what}: owners {o:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cameras_are_balanced_taken_over_and_handed_over_across_nodes() {
    let store = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut nats = Nats::start(port, store.path());
    let url = format!("nats://127.0.0.1:{port}");
    let node = |name: &str| Server::start(&["--nats", &url, "--node-id", name, "--lease-s", "3"]);
    let (n1, n2, n3) = (node("n1"), node("n2"), node("n3"));

    // Every result the nodes publish, as the broker delivers it.
    let client = async_nats::connect(url.as_str()).await.expect("the test connects to NATS");
    let mut sub = client.subscribe("darf.v1.results.>").await.unwrap();
    let seen: Arc<Mutex<Vec<Seen>>> = Arc::default();
    let collector = {
        let seen = Arc::clone(&seen);
        tokio::spawn(async move {
            while let Some(message) = sub.next().await {
                let Ok(v) = serde_json::from_slice::<Value>(&message.payload) else { continue };
                if v["type"] != "result" {
                    continue;
                }
                seen.lock().unwrap_or_else(|p| p.into_inner()).push(Seen {
                    camera: v["camera_id"].as_str().unwrap_or_default().to_owned(),
                    node: v["node"].as_str().unwrap_or_default().to_owned(),
                    lease: v["lease"].as_u64().unwrap_or_default(),
                    frame: v["result"]["frame"].as_u64().unwrap_or_default(),
                    at: Instant::now(),
                    bytes: message.payload.len(),
                });
            }
        })
    };

    // Six looped clips registered on one node are the cluster's: two each.
    let http = reqwest::Client::new();
    let video = shared().join("data/video/test_video.mp4");
    let ids: Vec<String> = (1..=6).map(|i| format!("cam{i}")).collect();
    for id in &ids {
        let response = http
            .post(n1.url("/v1/cameras"))
            .json(&serde_json::json!({ "id": id, "uri": video, "loop": true }))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 201, "{}", response.text().await.unwrap());
    }
    let again = http.post(n2.url("/v1/cameras")).json(&serde_json::json!({ "id": "cam1", "uri": video })).send().await.unwrap();
    assert_eq!(again.status(), 409, "an id taken on another node is taken");
    let balanced = wait_owners(&http, &n2, Duration::from_secs(30), "2–2–2", |o| {
        o.len() == 6 && per_node(o).values().all(|&n| n == 2) && per_node(o).len() == 3
    })
    .await;
    eprintln!("owners: {balanced:?}");
    let one: Value = http.get(n3.url("/v1/cameras/cam1")).send().await.unwrap().json().await.unwrap();
    assert_eq!(one["node"], balanced["cam1"].as_str(), "one camera, shown by any node: {one}");
    assert_eq!(http.get(n3.url("/v1/cameras/nope")).send().await.unwrap().status(), 404);
    // Every node lists the same owners.
    for other in [&n1, &n3] {
        wait_owners(&http, other, Duration::from_secs(5), "the same owners on every node", |o| *o == balanced).await;
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let silent: Vec<&String> = {
            let seen = seen.lock().unwrap();
            ids.iter().filter(|id| !seen.iter().any(|s| &s.camera == *id && s.node == balanced[*id])).collect()
        };
        if silent.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "no result of {silent:?} from their owners {balanced:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // kill -9 a node: its cameras run on the others within the lease and a margin.
    let victims: BTreeSet<String> = balanced.iter().filter(|(_, n)| *n == "n3").map(|(c, _)| c.clone()).collect();
    let killed_at = Instant::now();
    unsafe { libc::kill(n3.pid() as i32, libc::SIGKILL) };
    drop(n3);
    let after_kill = wait_owners(&http, &n1, Duration::from_secs(15), "taken over after kill -9", |o| {
        o.len() == 6 && !o.values().any(|n| n == "n3")
    })
    .await;
    let takeover = killed_at.elapsed().as_secs_f64();
    eprintln!("kill -9: cameras owned again after {takeover:.2} s (lease 3 s)");
    // The lease runs out 2–3 s after its last renewal; the next round claims it.
    assert!(takeover < 3.0 + 2.0, "take-over took {takeover:.2} s");
    assert_eq!(per_node(&after_kill).values().copied().collect::<Vec<_>>(), vec![3, 3], "{after_kill:?}");
    // Results resume: the first result of each taken-over camera from its new owner.
    let deadline = Instant::now() + Duration::from_secs(20);
    let gaps: Vec<f64> = loop {
        let seen = seen.lock().unwrap().clone();
        let firsts: Vec<f64> = victims
            .iter()
            .filter_map(|c| seen.iter().find(|s| &s.camera == c && s.node != "n3" && s.at > killed_at).map(|s| (s.at - killed_at).as_secs_f64()))
            .collect();
        if firsts.len() == victims.len() {
            break firsts;
        }
        assert!(Instant::now() < deadline, "results of {victims:?} did not resume");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    eprintln!("kill -9: results resumed after {gaps:?} s");
    // The new owner opens the clip and its first frame waits for a worker of a loaded node.
    assert!(gaps.iter().all(|&g| g < 3.0 + 2.0 + 10.0), "failover gaps {gaps:?}");

    // SIGTERM: the node hands its cameras back at once and another takes them.
    let leaving: BTreeSet<String> = after_kill.iter().filter(|(_, n)| *n == "n2").map(|(c, _)| c.clone()).collect();
    let termed_at = Instant::now();
    unsafe { libc::kill(n2.pid() as i32, libc::SIGTERM) };
    let handed = wait_owners(&http, &n1, Duration::from_secs(10), "handed over after SIGTERM", |o| {
        leaving.iter().all(|c| o.get(c).is_some_and(|n| n == "n1"))
    })
    .await;
    let handover = termed_at.elapsed().as_secs_f64();
    eprintln!("SIGTERM: {leaving:?} handed over in {handover:.2} s");
    assert!(handover < 2.0, "hand-over took {handover:.2} s");
    assert_eq!(handed.len(), 6);
    let (code, _) = n2.terminate(Duration::from_secs(20));
    assert_eq!(code, Some(0), "a drained node exits cleanly");

    // The NATS server restarts: the node reconnects and its cameras carry on.
    drop(nats);
    tokio::time::sleep(Duration::from_secs(1)).await;
    nats = Nats::start(port, store.path());
    let restarted_at = Instant::now();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let resumed: BTreeSet<String> =
            seen.lock().unwrap().iter().filter(|s| s.at > restarted_at && s.node == "n1").map(|s| s.camera.clone()).collect();
        if resumed.len() == 6 {
            break;
        }
        assert!(Instant::now() < deadline, "after the NATS restart only {resumed:?} publish again");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    eprintln!("NATS restart: all six cameras publish again after {:.1} s", restarted_at.elapsed().as_secs_f64());

    // Per camera and lease, results come in frame order, each frame once.
    let seen = seen.lock().unwrap().clone();
    let mut runs: BTreeMap<(String, u64), Vec<u64>> = BTreeMap::new();
    for s in &seen {
        runs.entry((s.camera.clone(), s.lease)).or_default().push(s.frame);
    }
    for ((camera, lease), frames) in &runs {
        assert!(frames.windows(2).all(|w| w[0] < w[1]), "{camera} lease {lease}: frames out of order or repeated: {frames:?}");
    }
    let mut bytes: Vec<usize> = seen.iter().map(|s| s.bytes).collect();
    bytes.sort_unstable();
    eprintln!("{} results; bytes per message: median {}, max {}", seen.len(), bytes[bytes.len() / 2], bytes[bytes.len() - 1]);
    collector.abort();
    drop(n1);
    drop(nats);
}
