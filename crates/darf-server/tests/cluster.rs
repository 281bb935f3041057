//! Three darf-server nodes on a real NATS JetStream server (Debian's `nats-server`) on
//! loopback: cameras balanced by lease, taken over when a node is killed, handed over at once
//! when one is stopped, and carried on when the NATS server restarts; a pushed camera's every
//! frame gets exactly one stored result through all of it.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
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

/// A producer on a vehicle: frames on `darf.v1.frames.<camera>` at `fps`, each published until
/// JetStream has stored it (the broker may be restarting), until `stop`. Frame [`GARBAGE`] is
/// not an image and frame [`BAD_TIME`] has a timestamp that is no number. Returns the stream
/// sequence of every frame stored, in push order.
const GARBAGE: usize = 5;
const BAD_TIME: usize = 6;

async fn push_frames(js: async_nats::jetstream::Context, camera: &str, fps: f64, stop: Arc<AtomicBool>, count: Arc<AtomicUsize>) -> Vec<u64> {
    let frames = common::kitti_jpegs();
    let started = Instant::now();
    let mut stored = Vec::new();
    for (n, frame) in frames.iter().cycle().enumerate() {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let due = started + Duration::from_secs_f64(n as f64 / fps);
        tokio::time::sleep(due.saturating_duration_since(Instant::now())).await;
        let mut headers = async_nats::HeaderMap::new();
        let time = if n == BAD_TIME { "soon".to_owned() } else { format!("{:.1}", n as f64 * 1e3 / fps) };
        headers.insert("Darf-Timestamp-Ms", time.as_str());
        let frame = if n == GARBAGE { &b"not a picture"[..] } else { &frame[..] };
        // The producer's retries are stored once.
        headers.insert("Nats-Msg-Id", format!("{camera}:{n}").as_str());
        loop {
            let sent = js.publish_with_headers(format!("darf.v1.frames.{camera}"), headers.clone(), frame.to_vec().into()).await;
            if let Ok(ack) = sent {
                if let Ok(ack) = ack.await {
                    if !ack.duplicate {
                        stored.push(ack.sequence);
                        count.fetch_add(1, Ordering::SeqCst);
                    }
                    break;
                }
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    stored
}

/// One camera's result messages as the results stream keeps them (after deduplication).
async fn stored_results(js: &async_nats::jetstream::Context, camera: &str) -> Vec<Value> {
    use async_nats::jetstream::consumer;
    use futures_util::TryStreamExt;
    let stream = js.get_stream("DARF_RESULTS").await.expect("the results stream");
    let subject = format!("darf.v1.results.{camera}");
    let mut counts = stream.info_with_subjects(&subject).await.expect("the stream's subjects");
    let mut count = 0;
    while let Some((_, n)) = counts.try_next().await.expect("subject counts") {
        count += n;
    }
    let reader = stream
        .create_consumer(consumer::pull::OrderedConfig { filter_subject: format!("darf.v1.results.{camera}"), ..Default::default() })
        .await
        .expect("an ordered consumer");
    let mut messages = reader.messages().await.expect("messages");
    let mut stored = Vec::new();
    for _ in 0..count {
        let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(10), messages.next()).await else { break };
        stored.push(serde_json::from_slice(&m.payload).expect("a stored result is JSON"));
    }
    stored
}

/// Frame → how many messages of `stored` are its.
fn per_frame(stored: &[Value]) -> BTreeMap<u64, usize> {
    let mut frames = BTreeMap::new();
    for v in stored {
        let frame = v["result"]["frame"].as_u64().or(v["frame"].as_u64()).expect("a stored result names its frame");
        *frames.entry(frame).or_insert(0) += 1;
    }
    frames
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
    let mut nodes: BTreeMap<String, Server> = ["n1", "n2", "n3"].into_iter().map(|n| (n.to_owned(), node(n))).collect();
    let idle_memory: Vec<f64> = nodes.values().map(Server::memory_mb).collect();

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

    // Five looped clips and a pushed camera registered on one node are the cluster's: two each.
    let http = reqwest::Client::new();
    let video = shared().join("data/video/test_video.mp4");
    let ids: Vec<String> = (1..=5).map(|i| format!("cam{i}")).chain(["push1".to_owned()]).collect();
    for id in &ids {
        let spec = match id.as_str() {
            // KITTI's camera, for the KITTI frames it is fed.
            "push1" => serde_json::json!({ "id": id, "push": true, "camera": { "fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9, "height_m": 1.65 } }),
            _ => serde_json::json!({ "id": id, "uri": video, "loop": true }),
        };
        let response = http.post(nodes["n1"].url("/v1/cameras")).json(&spec).send().await.unwrap();
        assert_eq!(response.status(), 201, "{}", response.text().await.unwrap());
    }
    let again = http.post(nodes["n2"].url("/v1/cameras")).json(&serde_json::json!({ "id": "cam1", "uri": video })).send().await.unwrap();
    assert_eq!(again.status(), 409, "an id taken on another node is taken");
    for (bad, why) in [
        (serde_json::json!({ "id": "push2", "push": true, "uri": video }), "a pushed camera has no uri"),
        (serde_json::json!({ "id": "push2", "push": true, "camera": { "fx": 700.0 } }), "a calibration without cx is refused"),
    ] {
        assert_eq!(http.post(nodes["n2"].url("/v1/cameras")).json(&bad).send().await.unwrap().status(), 400, "{why}");
    }
    // The producer pushes from the start, through the failovers and the broker's restart.
    let js = async_nats::jetstream::new(client.clone());
    let stop_pushing = Arc::new(AtomicBool::new(false));
    let pushed_count = Arc::new(AtomicUsize::new(0));
    let pusher = tokio::spawn(push_frames(js.clone(), "push1", 2.0, Arc::clone(&stop_pushing), Arc::clone(&pushed_count)));
    let balanced = wait_owners(&http, &nodes["n2"], Duration::from_secs(30), "2–2–2", |o| {
        o.len() == 6 && per_node(o).values().all(|&n| n == 2) && per_node(o).len() == 3
    })
    .await;
    eprintln!("owners: {balanced:?}");
    let one: Value = http.get(nodes["n3"].url("/v1/cameras/cam1")).send().await.unwrap().json().await.unwrap();
    assert_eq!(one["node"], balanced["cam1"].as_str(), "one camera, shown by any node: {one}");
    assert_eq!(http.get(nodes["n3"].url("/v1/cameras/nope")).send().await.unwrap().status(), 404);
    // Every node lists the same owners.
    for other in ["n1", "n3"] {
        wait_owners(&http, &nodes[other], Duration::from_secs(5), "the same owners on every node", |o| *o == balanced).await;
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
    tokio::time::sleep(Duration::from_secs(3)).await;
    for ((name, server), idle) in nodes.iter().zip(&idle_memory) {
        let list: Vec<Value> = http.get(server.url("/v1/cameras")).send().await.unwrap().json().await.unwrap();
        let fps: f64 = list.iter().filter(|c| c["node"] == name.as_str()).map(|c| c["fps"].as_f64().unwrap_or(0.0)).sum();
        eprintln!("{name}: 2 cameras, {fps:.1} results/s, memory {:.0} MiB (idle {idle:.0} MiB)", server.memory_mb());
    }

    // kill -9 the pushed camera's node: its cameras run on the others within the lease and a margin.
    let killed = balanced["push1"].clone();
    let victims: BTreeSet<String> = balanced.iter().filter(|(_, n)| **n == killed).map(|(c, _)| c.clone()).collect();
    let killed_at = Instant::now();
    let server = nodes.remove(&killed).unwrap();
    unsafe { libc::kill(server.pid() as i32, libc::SIGKILL) };
    drop(server);
    let watcher = nodes.keys().next().unwrap().clone();
    let after_kill = wait_owners(&http, &nodes[&watcher], Duration::from_secs(15), "taken over after kill -9", |o| {
        o.len() == 6 && !o.values().any(|n| *n == killed)
    })
    .await;
    let takeover = killed_at.elapsed().as_secs_f64();
    eprintln!("kill -9: cameras owned again after {takeover:.2} s (lease 3 s)");
    // The lease runs out 2–3 s after its last renewal; the next round claims it.
    assert!(takeover < 3.0 + 2.0, "take-over took {takeover:.2} s");
    assert_eq!(per_node(&after_kill).values().copied().collect::<Vec<_>>(), vec![3, 3], "{after_kill:?}");
    // Results resume: the gap from each taken-over camera's last result by the killed node to
    // its first by the new owner, and the frames a live source would have sent meanwhile.
    let deadline = Instant::now() + Duration::from_secs(20);
    let gaps: Vec<(String, f64, f64)> = loop {
        let seen = seen.lock().unwrap().clone();
        let gaps: Vec<(String, f64, f64)> = victims
            .iter()
            .filter_map(|c| {
                let before: Vec<&Seen> = seen.iter().filter(|s| &s.camera == c && s.node == killed).collect();
                let last = before.last()?.at;
                let first = seen.iter().find(|s| &s.camera == c && s.node != killed && s.at > killed_at)?.at;
                let rate = before.len().saturating_sub(1) as f64 / (last - before[0].at).as_secs_f64().max(1e-3);
                Some((c.clone(), (first - last).as_secs_f64(), rate))
            })
            .collect();
        if gaps.len() == victims.len() {
            break gaps;
        }
        assert!(Instant::now() < deadline, "results of {victims:?} did not resume");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    for (camera, gap, rate) in &gaps {
        eprintln!("kill -9: {camera}: no result for {gap:.2} s (results at {rate:.1}/s before: {:.0} frames of a live source)", gap * rate);
    }
    // The new owner opens the clip and its first frame waits for a worker of a loaded node.
    assert!(gaps.iter().all(|(_, g, _)| *g < 3.0 + 2.0 + 10.0), "failover gaps {gaps:?}");

    // SIGTERM the node that now runs the pushed camera, unless it is the watcher: it hands
    // its cameras back at once and the other takes them.
    let leaving_node = if after_kill["push1"] != watcher { after_kill["push1"].clone() } else { nodes.keys().find(|n| **n != watcher).unwrap().clone() };
    let stays = nodes.keys().find(|n| **n != leaving_node).unwrap().clone();
    let leaving: BTreeSet<String> = after_kill.iter().filter(|(_, n)| **n == leaving_node).map(|(c, _)| c.clone()).collect();
    let termed_at = Instant::now();
    let server = nodes.remove(&leaving_node).unwrap();
    unsafe { libc::kill(server.pid() as i32, libc::SIGTERM) };
    let handed = wait_owners(&http, &nodes[&stays], Duration::from_secs(10), "handed over after SIGTERM", |o| {
        leaving.iter().all(|c| o.get(c).is_some_and(|n| *n == stays))
    })
    .await;
    let handover = termed_at.elapsed().as_secs_f64();
    eprintln!("SIGTERM: {leaving:?} handed over in {handover:.2} s");
    assert!(handover < 2.0, "hand-over took {handover:.2} s");
    assert_eq!(handed.len(), 6);
    let (code, _) = server.terminate(Duration::from_secs(20));
    assert_eq!(code, Some(0), "a drained node exits cleanly");
    let n1 = nodes.remove(&stays).unwrap();

    // The NATS server restarts: the node reconnects and its cameras carry on.
    drop(nats);
    tokio::time::sleep(Duration::from_secs(1)).await;
    nats = Nats::start(port, store.path());
    let restarted_at = Instant::now();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let resumed: BTreeSet<String> =
            seen.lock().unwrap().iter().filter(|s| s.at > restarted_at && s.node == stays).map(|s| s.camera.clone()).collect();
        if resumed.len() == 6 {
            break;
        }
        assert!(Instant::now() < deadline, "after the NATS restart only {resumed:?} publish again");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    eprintln!("NATS restart: all six cameras publish again after {:.1} s", restarted_at.elapsed().as_secs_f64());

    // Every pushed frame has exactly one stored result, across the kill, the hand-over and the
    // broker's restart.
    tokio::time::sleep(Duration::from_secs(2)).await;
    // However fast the steps above went, the producer's frames span them all: more than 30.
    let deadline = Instant::now() + Duration::from_secs(30);
    while pushed_count.load(Ordering::SeqCst) <= 30 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    stop_pushing.store(true, Ordering::SeqCst);
    let pushed = pusher.await.expect("the producer");
    // The frames that waited while six cameras shared one node's worker are worked off alone.
    for id in ids.iter().filter(|id| id.starts_with("cam")) {
        assert_eq!(http.delete(n1.url(&format!("/v1/cameras/{id}"))).send().await.unwrap().status(), 204);
    }
    let deadline = Instant::now() + Duration::from_secs(90);
    let (stored, messages) = loop {
        let messages = stored_results(&js, "push1").await;
        let stored = per_frame(&messages);
        if pushed.iter().all(|f| stored.contains_key(f)) || Instant::now() > deadline {
            break (stored, messages);
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    let lost: Vec<&u64> = pushed.iter().filter(|f| !stored.contains_key(f)).collect();
    let twice: Vec<(&u64, &usize)> = stored.iter().filter(|(_, n)| **n != 1).collect();
    eprintln!("pushed camera: {} frames pushed, {} results stored, {} lost", pushed.len(), stored.len(), lost.len());
    assert!(pushed.len() > 30, "the producer pushed {} frames", pushed.len());
    assert!(lost.is_empty(), "pushed frames without a result: {lost:?}");
    assert!(twice.is_empty(), "pushed frames with more than one result: {twice:?}");
    assert_eq!(stored.len(), pushed.len(), "results for frames never pushed");
    // A frame that is no picture and one whose time is no number get an error naming them; the
    // camera goes on past both.
    for (n, error) in [(GARBAGE, "bad_image"), (BAD_TIME, "bad_timestamp")] {
        let m = messages.iter().find(|v| v["frame"].as_u64() == Some(pushed[n])).unwrap_or_else(|| panic!("no error result for frame {n}"));
        assert_eq!((&m["type"], &m["error"]), (&Value::from("error"), &Value::from(error)), "{m}");
    }
    let others: Vec<&Value> = messages.iter().filter(|v| v["type"] != "result").collect();
    assert!(messages.iter().filter(|v| v["type"] == "result").count() >= pushed.len() - 2, "the camera went on past its bad frames: {others:?}");
    // Its own calibration went with it to every owner: ranged with a camera (the others,
    // without one, by the depth net's metres).
    let methods: BTreeSet<(String, String)> = messages
        .iter()
        .filter(|v| v["type"] == "result")
        .map(|v| (v["node"].as_str().unwrap_or_default().to_owned(), v["result"]["ranging"]["method"].as_str().unwrap_or_default().to_owned()))
        .collect();
    let owners: BTreeSet<&String> = methods.iter().map(|(node, _)| node).collect();
    eprintln!("pushed camera: ranged by {methods:?}");
    assert!(owners.len() >= 2, "the pushed camera's results come from one node: {methods:?}");
    assert!(methods.iter().all(|(_, m)| m != "depth-metric" && !m.is_empty()), "ranged without its calibration: {methods:?}");
    let pulled: Vec<Value> = stored_results(&js, "cam1").await;
    assert!(pulled.iter().filter(|v| v["type"] == "result").all(|v| v["result"]["ranging"]["method"] == "depth-metric"), "a camera without its own calibration ranges by the net's metres");

    // Per camera and lease, results come in frame order (a pushed frame's result published
    // again after a lost acknowledgement is the same message, stored once).
    let seen = seen.lock().unwrap().clone();
    let mut runs: BTreeMap<(String, u64), Vec<u64>> = BTreeMap::new();
    for s in &seen {
        runs.entry((s.camera.clone(), s.lease)).or_default().push(s.frame);
    }
    for ((camera, lease), frames) in &mut runs {
        if camera == "push1" {
            frames.dedup();
        }
        assert!(frames.windows(2).all(|w| w[0] < w[1]), "{camera} lease {lease}: frames out of order or repeated: {frames:?}");
    }
    let metrics = n1.metrics().await;
    let published = common::metric(&metrics, "darf_results_publish_seconds_count").unwrap_or(f64::NAN);
    let total_s = common::metric(&metrics, "darf_results_publish_seconds_sum").unwrap_or(f64::NAN);
    eprintln!("{stays}: {published} results published, {:.2} ms from publish to acknowledgement on average", total_s / published * 1e3);
    let mut bytes: Vec<usize> = seen.iter().map(|s| s.bytes).collect();
    bytes.sort_unstable();
    eprintln!("{} results; bytes per message: median {}, max {}", seen.len(), bytes[bytes.len() / 2], bytes[bytes.len() - 1]);
    collector.abort();
    drop(n1);
    drop(nats);
}
