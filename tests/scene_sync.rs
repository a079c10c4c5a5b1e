//! Issue 15, part 2 on the local store: servers that share one scenes folder (a network volume mounted by every
//! replica) converge. Three real servers on loopback poll the folder every 200 ms; a scene uploaded through one is
//! served by the others, replaced through one under a steady query load on all three with no failed query; one
//! killed in the middle of an upload leaves the live version served and no partial file; a scene deleted through
//! one disappears from the others. Object storage (the S3 bucket) is not built yet.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use reqwest::blocking::Client;
use serde_json::Value;

mod support;

use support::{ADMIN_TOKEN, ServerProcess, demo_model, frame_jpeg, kinect_form, manifest_dir};

const POLL_MS: &str = "200";
/// Generous against a loaded CI machine: a sync is one poll plus building a model (about 0.2 s for the demo).
const CONVERGED_WITHIN: Duration = Duration::from_secs(20);

fn client() -> Client {
    Client::builder().timeout(Duration::from_secs(60)).build().expect("client")
}

fn sparse_model() -> Vec<u8> {
    std::fs::read(manifest_dir().join("models/redkitchen-sparse.onnx")).expect("sparse demo")
}

/// The sha256 each server shows for `scene` (None: 404).
fn shown_sha(client: &Client, server: &ServerProcess, scene: &str) -> Option<String> {
    let response = client.get(server.url(&format!("/v1/scenes/{scene}"))).send().expect("show");
    match response.status().as_u16() {
        404 => None,
        200 => Some(response.json::<Value>().expect("json")["sha256"].as_str().expect("sha256").to_owned()),
        other => panic!("GET /v1/scenes/{scene}: {other}"),
    }
}

/// Waits until every server shows `expected` for `scene`; returns how long that took.
fn converge(client: &Client, servers: &[ServerProcess], scene: &str, expected: Option<&str>) -> Duration {
    let started = Instant::now();
    while servers.iter().any(|s| shown_sha(client, s, scene).as_deref() != expected) {
        assert!(started.elapsed() < CONVERGED_WITHIN, "{scene} did not converge to {expected:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    started.elapsed()
}

fn put(client: &Client, server: &ServerProcess, scene: &str, bytes: Vec<u8>) -> (u16, String) {
    let response = client
        .put(server.url(&format!("/v1/scenes/{scene}")))
        .bearer_auth(ADMIN_TOKEN)
        .body(bytes)
        .send()
        .expect("upload");
    let status = response.status().as_u16();
    let body: Value = response.json().expect("json");
    (status, body["sha256"].as_str().expect("the answer names the live version").to_owned())
}

#[test]
fn three_servers_sharing_a_folder_converge_on_register_replace_under_load_and_delete() {
    let dir = tempfile::tempdir().expect("tempdir");
    let servers: Vec<ServerProcess> = (0..3)
        .map(|_| ServerProcess::start(dir.path(), &[("ASCORE_STORE_POLL_INTERVAL_MS", POLL_MS)]))
        .collect();
    let client = client();

    let (status, first_sha) = put(&client, &servers[0], "shared", demo_model());
    assert_eq!(status, 201);
    let took = converge(&client, &servers, "shared", Some(&first_sha));
    eprintln!("registered through one server, shown by all three after {} ms", took.as_millis());
    for server in &servers {
        let response = client
            .post(server.url("/v1/scenes/shared/localize"))
            .multipart(kinect_form(frame_jpeg(60)))
            .send();
        let body: Value = response.expect("localize").json().expect("json");
        assert_eq!(body["localized"], true, "{body}");
    }

    // A steady load on every server while server 1 replaces the scene: every query answers 200 (each on the
    // model it started with), and then all serve the new file.
    let stop = Arc::new(AtomicBool::new(false));
    let (answered, failed) = (Arc::new(AtomicUsize::new(0)), Arc::new(Mutex::new(Vec::new())));
    let load: Vec<_> = servers
        .iter()
        .map(|server| {
            let url = server.url("/v1/scenes/shared/localize");
            let (stop, answered, failed) = (stop.clone(), answered.clone(), failed.clone());
            std::thread::spawn(move || {
                let client = self::client();
                let mut frame = 60;
                while !stop.load(Ordering::Relaxed) {
                    let response = client.post(&url).multipart(kinect_form(frame_jpeg(frame))).send();
                    match response.map(|r| r.status().as_u16()) {
                        Ok(200) => {
                            answered.fetch_add(1, Ordering::Relaxed);
                        }
                        other => failed.lock().expect("failures").push(format!("{other:?}")),
                    }
                    frame = if frame == 98 { 60 } else { frame + 2 };
                }
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let (status, second_sha) = put(&client, &servers[1], "shared", sparse_model());
    assert_eq!(status, 200, "a replacement");
    assert_ne!(second_sha, first_sha);
    let took = converge(&client, &servers, "shared", Some(&second_sha));
    std::thread::sleep(Duration::from_millis(500));
    stop.store(true, Ordering::Relaxed);
    for thread in load {
        thread.join().expect("load thread");
    }
    let failed = failed.lock().expect("failures");
    eprintln!(
        "replaced through one server, shown by all after {} ms; {} queries answered, {} failed",
        took.as_millis(),
        answered.load(Ordering::Relaxed),
        failed.len()
    );
    assert!(failed.is_empty(), "queries failed during the replacement: {failed:?}");
    assert!(answered.load(Ordering::Relaxed) >= 6, "the load ran on every server");

    // Each server counted the change another made (and not its own).
    let metrics = |server: &ServerProcess| {
        client.get(server.url("/metrics")).send().expect("metrics").text().expect("text")
    };
    let counted = |text: &str, operation: &str| {
        text.lines().any(|l| {
            l.starts_with("ascore_scene_operations_total")
                && l.contains(&format!("operation=\"{operation}\""))
        })
    };
    let (zero, one, two) = (metrics(&servers[0]), metrics(&servers[1]), metrics(&servers[2]));
    assert!(!counted(&zero, "sync_register") && counted(&zero, "sync_replace"));
    assert!(counted(&one, "sync_register") && !counted(&one, "sync_replace"));
    assert!(counted(&two, "sync_register") && counted(&two, "sync_replace"));

    // A server killed in the middle of an upload changes nothing: the others keep serving the live version and
    // the folder holds the scene's file alone.
    let mut servers = servers;
    let victim = servers.remove(0);
    let body = demo_model();
    let mut upload = std::net::TcpStream::connect(victim.address).expect("connect");
    write!(
        upload,
        "PUT /v1/scenes/shared HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {ADMIN_TOKEN}\r\n\
         Content-Type: application/octet-stream\r\nContent-Length: {}\r\n\r\n",
        victim.address,
        body.len()
    )
    .expect("headers");
    upload.write_all(&body[..body.len() / 2]).expect("half the body");
    std::thread::sleep(Duration::from_millis(200));
    victim.kill();
    std::thread::sleep(Duration::from_millis(1000)); // five intervals
    for server in &servers {
        assert_eq!(shown_sha(&client, server, "shared").as_deref(), Some(second_sha.as_str()));
    }
    let files: Vec<String> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into())
        .collect();
    assert_eq!(files, ["shared.onnx"], "no partial file, visible or hidden");

    let delete =
        client.delete(servers[1].url("/v1/scenes/shared")).bearer_auth(ADMIN_TOKEN).send().expect("delete");
    assert_eq!(delete.status().as_u16(), 204);
    let took = converge(&client, &servers, "shared", None);
    eprintln!("deleted through one server, gone from the other after {} ms", took.as_millis());
    assert!(counted(&metrics(&servers[0]), "sync_delete") && !counted(&metrics(&servers[1]), "sync_delete"));
}
