//! Issue 17: a capture uploaded over HTTP becomes a scene. Real servers on loopback with the real trainer
//! (`ASCORE_TRAINER`, set by tests/run.sh to the venv's `ascore-train`), real capture archives made from the
//! shared RedKitchen frames, the shared ALIKE-n encoder:
//! - a capture followed by its server-sent events to `done`, the scene then localizing frames it did not map;
//! - a server killed during a job and started again over the same jobs folder: the job runs again and finishes,
//!   or, with one attempt allowed, fails with the reason; the leftover mapping process is stopped; a server
//!   stopped by SIGTERM stops the run first and gives the attempt back;
//! - two captures at once: the second queues, both finish; a cancelled job stops its process and the old scene
//!   still serves;
//! - hostile archives refused with problem+json, nothing left in the jobs folder or written outside it;
//! - the same over gRPC (`ascore.v1.Jobs`): a capture in chunks, `Watch` followed to `done`, `Cancel` of an
//!   ended job refused with its stable code.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use reqwest::blocking::Client;
use serde_json::Value;

mod support;

use support::{ADMIN_TOKEN, ServerProcess, frame_jpeg, kinect_form, manifest_dir};

/// A job of 50 frames takes 12 s of the trainer on two idle cores; CI shares its two with other tests.
const JOB_WITHIN: Duration = Duration::from_secs(600);

fn client() -> Client {
    Client::builder().timeout(Duration::from_secs(120)).build().expect("client")
}

fn trainer() -> String {
    std::env::var("ASCORE_TRAINER").unwrap_or_else(|_| {
        panic!("set ASCORE_TRAINER to the trainer command (tests/run.sh sets the venv's)")
    })
}

fn frames_dir() -> PathBuf {
    manifest_dir().join("../shared/data/7scenes-redkitchen/frames")
}

fn encoder() -> String {
    manifest_dir().join("../shared/pretrained/alike/alike-n.pth").to_string_lossy().into_owned()
}

/// Archive entries: (name, bytes).
type Files = Vec<(String, Vec<u8>)>;

/// A flat-layout capture (frame-N.color.jpg, .depth.png, .pose.txt) of the shared frames `indices`.
fn capture_files(indices: impl IntoIterator<Item = usize>) -> Files {
    let mut files = Vec::new();
    for index in indices {
        for suffix in ["color.jpg", "depth.png", "pose.txt"] {
            let name = format!("frame-{index:06}.{suffix}");
            files.push((name.clone(), std::fs::read(frames_dir().join(&name)).expect("shared frame")));
        }
    }
    files
}

fn tar_of(files: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for (name, bytes) in files {
        let mut header = tar::Header::new_gnu();
        header.set_size(bytes.len() as u64);
        header.set_mode(0o644);
        header.set_cksum();
        builder.append_data(&mut header, name, bytes.as_slice()).expect("tar entry");
    }
    builder.into_inner().expect("tar")
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    encoder.write_all(bytes).expect("gzip");
    encoder.finish().expect("gzip")
}

/// The 50 even frames 0-98: the trainer maps 31 and holds out 10 (gap 2), in 12 s on two idle cores.
fn kitchen_capture() -> Vec<u8> {
    gzip(&tar_of(&capture_files((0..100).step_by(2))))
}

struct JobServer {
    server: ServerProcess,
    jobs: PathBuf,
}

fn start(root: &Path, env: &[(&str, &str)]) -> JobServer {
    let (scenes, jobs) = (root.join("scenes"), root.join("jobs"));
    std::fs::create_dir_all(&scenes).expect("scenes folder");
    let (trainer, encoder) = (trainer(), encoder());
    let mut all = vec![
        ("ASCORE_JOBS_TRAINER", trainer.as_str()),
        ("ASCORE_JOBS_ENCODER", encoder.as_str()),
        ("ASCORE_JOBS_DIR", jobs.to_str().expect("utf-8 path")),
        ("ASCORE_JOBS_THREADS", "2"),
    ];
    all.extend_from_slice(env);
    JobServer { server: ServerProcess::start(&scenes, &all), jobs }
}

fn upload(
    client: &Client,
    server: &ServerProcess,
    scene: &str,
    query: &str,
    archive: Vec<u8>,
) -> (u16, Value) {
    let response = client
        .post(server.url(&format!("/v1/scenes/{scene}/captures{query}")))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", "application/octet-stream")
        .body(archive)
        .send()
        .expect("POST captures");
    let status = response.status().as_u16();
    let problem = response.headers().get("content-type").is_some_and(|v| v == "application/problem+json");
    let location = response.headers().get("location").map(|v| v.to_str().expect("location").to_owned());
    let body: Value = response.json().expect("JSON answer");
    if status == 202 {
        assert_eq!(location, Some(format!("/v1/jobs/{}", body["id"].as_str().expect("id"))));
    } else {
        assert!(problem, "{status}: {body}");
    }
    (status, body)
}

fn job(client: &Client, server: &ServerProcess, id: &str) -> Value {
    let response =
        client.get(server.url(&format!("/v1/jobs/{id}"))).bearer_auth(ADMIN_TOKEN).send().expect("GET job");
    assert_eq!(response.status(), 200);
    response.json().expect("job")
}

fn list_jobs(client: &Client, server: &ServerProcess) -> Value {
    let response = client.get(server.url("/v1/jobs")).bearer_auth(ADMIN_TOKEN).send().expect("GET jobs");
    assert_eq!(response.status(), 200);
    response.json().expect("jobs")
}

/// Waits until the job's trainer runs in `work` (and, with `pid_file`, has its pid file, by which the next
/// server finds a leftover run).
fn wait_for_trainer(work: &Path, pid_file: bool) {
    let started = Instant::now();
    while (pid_file && !work.join("pid").is_file()) || processes_in(work).is_empty() {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the trainer did not start in {}",
            work.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn wait_for(client: &Client, server: &ServerProcess, id: &str, done: impl Fn(&Value) -> bool) -> Value {
    let started = Instant::now();
    loop {
        let record = job(client, server, id);
        if done(&record) {
            return record;
        }
        assert!(started.elapsed() < JOB_WITHIN, "job {id} stuck: {record}\n{}", server.log());
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The `job` events of `GET /v1/jobs/{id}/events` until the stream ends (after a final state).
fn follow_events(server: &ServerProcess, id: &str) -> Vec<Value> {
    let response = Client::builder()
        .timeout(JOB_WITHIN)
        .build()
        .expect("client")
        .get(server.url(&format!("/v1/jobs/{id}/events")))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .expect("GET events");
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "text/event-stream");
    let mut events = Vec::new();
    let mut kind = String::new();
    for line in BufReader::new(response).lines() {
        let line = line.expect("event stream line");
        if let Some(name) = line.strip_prefix("event: ") {
            kind = name.to_owned();
        } else if let Some(data) = line.strip_prefix("data: ") {
            assert_eq!(kind, "job");
            events.push(serde_json::from_str(data).expect("event data is a job record"));
        }
    }
    events
}

fn pose_of(index: usize) -> nalgebra::Matrix4<f64> {
    let text =
        std::fs::read_to_string(frames_dir().join(format!("frame-{index:06}.pose.txt"))).expect("pose");
    let values: Vec<f64> = text.split_whitespace().map(|v| v.parse().expect("number")).collect();
    nalgebra::Matrix4::from_row_slice(&values)
}

fn localize(client: &Client, server: &ServerProcess, scene: &str, index: usize) -> Value {
    let response = client
        .post(server.url(&format!("/v1/scenes/{scene}/localize")))
        .multipart(kinect_form(frame_jpeg(index)))
        .send()
        .expect("localize");
    assert_eq!(response.status(), 200);
    response.json().expect("answer")
}

fn sha_of(client: &Client, server: &ServerProcess, scene: &str) -> Option<String> {
    let response = client.get(server.url(&format!("/v1/scenes/{scene}"))).send().expect("GET scene");
    (response.status() == 200)
        .then(|| response.json::<Value>().expect("scene")["sha256"].as_str().expect("a string").to_owned())
}

/// Processes whose working folder is inside `folder` (a job's trainer runs in its work folder).
fn processes_in(folder: &Path) -> Vec<u32> {
    let folder = folder.canonicalize().unwrap_or_else(|_| folder.to_owned());
    std::fs::read_dir("/proc")
        .expect("/proc")
        .flatten()
        .filter_map(|entry| entry.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read_link(format!("/proc/{pid}/cwd")).is_ok_and(|cwd| cwd.starts_with(&folder))
        })
        .collect()
}

/// What the jobs folder holds besides job folders that belong to `keep`.
fn jobs_folder_entries(jobs: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(jobs)
        .map(|entries| entries.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    names.sort();
    names
}

#[test]
fn a_capture_becomes_a_scene_that_localizes_frames_it_did_not_map() {
    let root = tempfile::tempdir().expect("temp");
    let JobServer { server, .. } = start(root.path(), &[]);
    let client = client();
    let archive = kitchen_capture();
    let archive_mb = archive.len() as f64 / 1e6;
    let uploaded = Instant::now();
    let (status, accepted) =
        upload(&client, &server, "kitchen", "?holdout_gap=2&min_accuracy_pct=80", archive);
    let accepted_after = uploaded.elapsed();
    assert_eq!(status, 202, "{accepted}");
    assert_eq!(accepted["capture"]["layout"], "flat");
    assert_eq!(accepted["capture"]["frames"], 50);
    assert_eq!(
        (accepted["capture"]["mapping_frames"].as_u64(), accepted["capture"]["heldout_frames"].as_u64()),
        (Some(31), Some(10))
    );
    assert_eq!(accepted["capture"]["extracted"]["images"], 100);
    let id = accepted["id"].as_str().expect("id").to_owned();

    let events = follow_events(&server, &id);
    eprintln!(
        "capture of {archive_mb:.1} MB: 202 after {accepted_after:?} (upload, extraction, check), done after {:?}, \
         {} events",
        uploaded.elapsed(),
        events.len()
    );
    let states: Vec<&str> = events.iter().map(|e| e["state"].as_str().expect("state")).collect();
    let last = events.last().expect("events");
    assert_eq!(last["state"], "done", "{last}\n{}", server.log());
    for state in ["running", "validating"] {
        assert!(states.contains(&state), "no {state} event among {states:?}");
    }
    let encoded: Vec<f64> = events
        .iter()
        .filter(|e| e["progress"]["stage"] == "encode")
        .map(|e| e["progress"]["done"].as_f64().expect("a number"))
        .collect();
    assert!(encoded.len() >= 3 && encoded.windows(2).all(|w| w[0] <= w[1]), "progress {encoded:?}");
    assert_eq!(encoded.last(), Some(&31.0));
    let accuracy = &last["accuracy"];
    assert_eq!(accuracy["source"], "held-out frames of this run");
    assert!(accuracy["pct_10cm_5deg"].as_f64().expect("a number") >= 80.0, "{accuracy}");
    assert_eq!(sha_of(&client, &server, "kitchen").as_deref(), last["sha256"].as_str());

    // Odd frames were in no part of the capture: each lies between two frames the job mapped or held out.
    let mut within = 0;
    for index in [17, 37, 57, 77, 97, 5, 45] {
        let answer = localize(&client, &server, "kitchen", index);
        if answer["localized"] == true {
            let (cm, deg) = support::pose_error(&answer, &pose_of(index));
            eprintln!("frame {index}: {cm:.1} cm, {deg:.2} deg");
            within += usize::from(cm < 10.0 && deg < 5.0);
        }
    }
    assert!(within >= 6, "{within} of 7 unseen frames within 10 cm / 5 deg");

    let metrics = client.get(server.url("/metrics")).send().expect("metrics").text().expect("text");
    assert!(metrics.contains("ascore_jobs_total{outcome=\"done\"} 1"), "{metrics}");
    assert!(metrics.contains("ascore_jobs{state=\"running\"} 0"), "{metrics}");
}

#[test]
fn a_job_interrupted_by_a_stopped_server_runs_again_or_fails_with_the_reason() {
    let root = tempfile::tempdir().expect("temp");
    let client = client();
    let JobServer { server, jobs } = start(root.path(), &[]);
    let (status, accepted) =
        upload(&client, &server, "kitchen", "?holdout_gap=2&min_accuracy_pct=80", kitchen_capture());
    assert_eq!(status, 202, "{accepted}");
    let id = accepted["id"].as_str().expect("a string").to_owned();
    wait_for(&client, &server, &id, |r| r["progress"]["stage"] == "encode");
    let work = jobs.join(&id).join("work");
    assert!(!processes_in(&work).is_empty(), "the trainer runs in the job's work folder");
    server.kill(); // SIGKILL: the trainer's process group outlives the server
    assert!(!processes_in(&work).is_empty(), "the trainer outlived the server (its own process group)");

    let JobServer { server, .. } = start(root.path(), &[]);
    let after = job(&client, &server, &id);
    assert!(
        after["events"][0]
            .as_str()
            .expect("an event")
            .contains("the server stopped during attempt 1 of 2; queued again"),
        "{after}"
    );
    let done = wait_for(&client, &server, &id, |r| {
        r["state"] != "queued" && r["state"] != "running" && r["state"] != "validating"
    });
    assert_eq!(done["state"], "done", "{done}\n{}", server.log());
    assert_eq!(done["attempt"], 2);
    assert!(
        server.log().contains("stopping a mapping run left by the previous server process"),
        "{}",
        server.log()
    );
    assert!(sha_of(&client, &server, "kitchen").is_some());

    // With one attempt allowed, the same interruption ends the job with the reason.
    let (status, accepted) = upload(&client, &server, "kitchen2", "?holdout_gap=2", kitchen_capture());
    assert_eq!(status, 202);
    let id = accepted["id"].as_str().expect("a string").to_owned();
    wait_for(&client, &server, &id, |r| r["state"] == "running");
    let work = jobs.join(&id).join("work");
    wait_for_trainer(&work, true);
    server.kill();
    let JobServer { server, .. } = start(root.path(), &[("ASCORE_JOBS_MAX_ATTEMPTS", "1")]);
    let failed = job(&client, &server, &id);
    assert_eq!(failed["state"], "failed");
    assert_eq!(failed["error"]["code"], "interrupted");
    assert!(failed["error"]["message"].as_str().expect("a string").contains("attempt 1 of 1"), "{failed}");
    // SIGKILL is delivered asynchronously: the process is gone within moments.
    let started = Instant::now();
    while !processes_in(&jobs.join(&id)).is_empty() {
        assert!(started.elapsed() < Duration::from_secs(5), "the leftover run was not stopped");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(sha_of(&client, &server, "kitchen2"), None);

    // A graceful stop (SIGTERM, as a deploy sends) stops the run and gives its attempt back: with one attempt
    // allowed, the next start still runs the job to the end.
    let (status, accepted) = upload(&client, &server, "kitchen3", "?holdout_gap=2", kitchen_capture());
    assert_eq!(status, 202);
    let id = accepted["id"].as_str().expect("id").to_owned();
    let work = jobs.join(&id).join("work");
    wait_for_trainer(&work, false);
    let mut server = server;
    server.terminate();
    let exited = server.wait_exit(Duration::from_secs(30)).expect("the server exits after SIGTERM");
    eprintln!("SIGTERM during a job: exited after {exited:?}");
    assert!(processes_in(&work).is_empty(), "the run was stopped before the server exited");
    let JobServer { server, .. } = start(root.path(), &[("ASCORE_JOBS_MAX_ATTEMPTS", "1")]);
    let queued = job(&client, &server, &id);
    assert!(
        queued["events"][0].as_str().expect("an event").contains("the server shut down during attempt 1"),
        "{queued}"
    );
    let done = wait_for(&client, &server, &id, |r| r["finished_at"].is_string());
    assert_eq!((done["state"].as_str(), done["attempt"].as_u64()), (Some("done"), Some(1)), "{done}");
}

#[test]
fn two_captures_queue_and_a_cancelled_job_leaves_the_old_scene_serving() {
    let root = tempfile::tempdir().expect("temp");
    let JobServer { server, jobs } = start(root.path(), &[]);
    let client = client();
    let archive = kitchen_capture();
    let (first, second) = std::thread::scope(|scope| {
        let a = scope.spawn(|| upload(&client, &server, "alpha", "?holdout_gap=2", archive.clone()));
        let b = scope.spawn(|| upload(&client, &server, "beta", "?holdout_gap=2", archive.clone()));
        (a.join().expect("upload thread"), b.join().expect("upload thread"))
    });
    assert_eq!((first.0, second.0), (202, 202));
    let ids = [
        first.1["id"].as_str().expect("a string").to_owned(),
        second.1["id"].as_str().expect("a string").to_owned(),
    ];
    // One place (jobs_concurrency 1): while one runs, the other waits.
    let started = Instant::now();
    loop {
        let states: Vec<String> = ids
            .iter()
            .map(|id| job(&client, &server, id)["state"].as_str().expect("a string").to_owned())
            .collect();
        if states.iter().any(|s| s == "running") {
            assert!(states.iter().any(|s| s == "queued"), "{states:?}");
            break;
        }
        assert!(started.elapsed() < JOB_WITHIN, "{states:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let listed = list_jobs(&client, &server);
    assert_eq!(listed["jobs"].as_array().expect("an array").len(), 2);
    for id in &ids {
        let record = wait_for(&client, &server, id, |r| r["finished_at"].is_string());
        assert_eq!(record["state"], "done", "{record}\n{}", server.log());
    }
    let alpha = sha_of(&client, &server, "alpha").expect("alpha registered");

    // A long regression job over alpha, cancelled while it runs: its process stops, alpha is unchanged.
    let (status, accepted) =
        upload(&client, &server, "alpha", "?method=regression&minutes=20&holdout_gap=2", archive);
    assert_eq!(status, 202, "{accepted}");
    let id = accepted["id"].as_str().expect("a string").to_owned();
    wait_for(&client, &server, &id, |r| r["state"] == "running");
    let work = jobs.join(&id).join("work");
    wait_for_trainer(&work, false);
    let response = client
        .delete(server.url(&format!("/v1/jobs/{id}")))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .expect("request");
    assert_eq!(response.status(), 200);
    let cancelled: Value = response.json().expect("JSON");
    assert_eq!(cancelled["state"], "cancelled", "{cancelled}");
    assert!(processes_in(&work).is_empty(), "the cancelled job's process is gone");
    assert_eq!(sha_of(&client, &server, "alpha").as_deref(), Some(alpha.as_str()));
    assert_eq!(localize(&client, &server, "alpha", 17)["localized"], true);
    // An ended job cannot be cancelled again.
    let again = client
        .delete(server.url(&format!("/v1/jobs/{id}")))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .expect("request");
    assert_eq!(again.status(), 409);
}

/// A tar entry with a raw name (the tar crate refuses to write `..` or absolute names, which is the point).
fn raw_tar_entry(name: &[u8], kind: tar::EntryType, link: Option<&str>, data: &[u8]) -> Vec<u8> {
    let mut header = tar::Header::new_ustar();
    header.as_ustar_mut().expect("ustar").name[..name.len()].copy_from_slice(name);
    header.set_entry_type(kind);
    header.set_size(data.len() as u64);
    header.set_mode(0o644);
    if let Some(link) = link {
        header.as_ustar_mut().expect("ustar").linkname[..link.len()].copy_from_slice(link.as_bytes());
    }
    header.set_cksum();
    let mut bytes = header.as_bytes().to_vec();
    bytes.extend_from_slice(data);
    bytes.resize(bytes.len().div_ceil(512) * 512, 0);
    bytes.extend_from_slice(&[0u8; 1024]);
    bytes
}

fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    for (name, data) in entries {
        writer.start_file(*name, options).expect("zip entry");
        writer.write_all(data).expect("zip data");
    }
    writer.finish().expect("zip").into_inner()
}

fn gray_png(width: u32, height: u32) -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(png::ColorType::Grayscale);
    let mut writer = encoder.write_header().expect("png header");
    writer.write_image_data(&vec![128u8; (width * height) as usize]).expect("png data");
    writer.finish().expect("png");
    bytes
}

#[test]
fn hostile_archives_are_refused_and_leave_nothing_behind() {
    let root = tempfile::tempdir().expect("temp");
    let JobServer { server, jobs } = start(
        root.path(),
        &[
            ("ASCORE_CAPTURE_MAX_ENTRIES", "200"),
            ("ASCORE_CAPTURE_MAX_EXPANDED_BYTES", "16000000"),
            ("ASCORE_MAX_IMAGE_PIXELS", "400000"),
        ],
    );
    let client = client();
    let good = capture_files((0..100).step_by(2));
    let with = |change: &dyn Fn(&mut Files)| {
        let mut files = good.clone();
        change(&mut files);
        gzip(&tar_of(&files))
    };
    let truncated = {
        let whole = tar_of(&good);
        // Cut inside a 512-byte block, so that it cannot pass for an archive that ends between two entries.
        whole[..whole.len() / 2 / 512 * 512 + 100].to_vec()
    };
    let outside = root.path().join("evil.txt");
    let mut bomb_entries = vec![0u8; 64 << 20];
    bomb_entries[0] = 1;
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "parent",
            raw_tar_entry(b"../evil.txt", tar::EntryType::Regular, None, b"x"),
            "outside the capture folder",
        ),
        (
            "absolute",
            raw_tar_entry(
                outside.to_str().expect("utf-8 path").as_bytes(),
                tar::EntryType::Regular,
                None,
                b"x",
            ),
            "outside the capture folder",
        ),
        ("symlink", raw_tar_entry(b"frames", tar::EntryType::Symlink, Some("/etc"), b""), "symbolic link"),
        ("hardlink", raw_tar_entry(b"passwd", tar::EntryType::Link, Some("/etc/passwd"), b""), "hard link"),
        (
            "zip bomb",
            zip_of(&[("frame-000000.depth.png", &bomb_entries)]),
            "expands to more than 16000000 bytes",
        ),
        ("gzip bomb", gzip(&tar_of(&[("zeros.bin".into(), bomb_entries.clone())])), "expands to more than"),
        ("zip symlink", zip_with_symlink(), "symbolic link"),
        (
            "too many entries",
            gzip(&tar_of(&(0..300).map(|i| (format!("notes/{i}.txt"), vec![b'x'])).collect::<Vec<_>>())),
            "more than 200 entries",
        ),
        (
            "image over the pixel limit",
            with(&|files| files[0].1 = gray_png(1000, 1000)),
            "1000x1000 = 1000000 pixels, more than the limit of 400000",
        ),
        (
            "missing pose",
            with(&|files| files.retain(|(n, _)| n != "frame-000004.pose.txt")),
            "without poses: frame-000004",
        ),
        (
            "non-finite pose",
            with(&|files| {
                let pose =
                    files.iter_mut().find(|(n, _)| n == "frame-000004.pose.txt").expect("the pose file");
                pose.1 = b"nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n".to_vec();
            }),
            "frame-000004.pose.txt: pose has non-finite values",
        ),
        ("truncated", gzip(&truncated), "truncated or corrupt"),
        (
            "not an archive",
            b"just some text, not an archive".to_vec(),
            "not a tar, gzip-compressed tar or zip",
        ),
        ("no frames", gzip(&tar_of(&[("readme.txt".into(), b"hello".to_vec())])), "not a dataset folder"),
    ];
    for (what, archive, expected) in cases {
        let (status, problem) = upload(&client, &server, "kitchen", "?holdout_gap=2", archive);
        assert_eq!((status, problem["code"].as_str()), (422, Some("invalid_capture")), "{what}: {problem}");
        let detail = problem["detail"].as_str().expect("a string");
        assert!(detail.contains(expected), "{what}: {detail}");
        assert!(
            !detail.contains(jobs.to_str().expect("utf-8 path")),
            "{what}: the answer names the server's folder: {detail}"
        );
        assert_eq!(jobs_folder_entries(&jobs), Vec::<String>::new(), "{what}: the jobs folder keeps nothing");
        assert!(
            !outside.exists() && !root.path().join("evil.txt").exists(),
            "{what}: a file was written outside"
        );
    }
    // Bad parameters are refused before the body is read; nothing is queued.
    for (query, code) in [
        ("?method=nerf", "invalid_request"),
        ("?minutes=5", "invalid_request"),
        ("?min_accuracy_pct=120", "invalid_request"),
    ] {
        let (status, problem) = upload(&client, &server, "kitchen", query, b"x".to_vec());
        assert_eq!((status, problem["code"].as_str()), (400, Some(code)), "{query}: {problem}");
    }
    let (status, problem) = upload(&client, &server, "Not.A.Scene", "", b"x".to_vec());
    assert_eq!((status, problem["code"].as_str()), (400, Some("invalid_scene_id")), "{problem}");
    let jobs_list = list_jobs(&client, &server);
    assert_eq!(jobs_list["jobs"], serde_json::json!([]));
    let metrics = client.get(server.url("/metrics")).send().expect("metrics").text().expect("text");
    assert!(metrics.contains("ascore_jobs_total{outcome=\"rejected\"} 14"), "{metrics}");
    // Without a token, and on a server without a trainer.
    let response = client.post(server.url("/v1/scenes/kitchen/captures")).body("x").send().expect("request");
    assert_eq!(response.status(), 401);
    let plain = ServerProcess::start(&root.path().join("scenes"), &[]);
    let (status, problem) = upload(&client, &plain, "kitchen", "", b"x".to_vec());
    assert_eq!((status, problem["code"].as_str()), (501, Some("captures_disabled")), "{problem}");
}

fn zip_with_symlink() -> Vec<u8> {
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    writer.add_symlink("frames", "/etc", zip::write::SimpleFileOptions::default()).expect("zip symlink");
    writer.finish().expect("zip").into_inner()
}

fn authorized<T>(message: T) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    let value = format!("Bearer {ADMIN_TOKEN}").parse().expect("metadata");
    request.metadata_mut().insert("authorization", value);
    request
}

#[test]
fn a_capture_over_grpc_is_watched_to_done() {
    use ascore::grpc::proto::{self, jobs_client::JobsClient};
    let root = tempfile::tempdir().expect("temp");
    let JobServer { server, .. } = start(root.path(), &[("ASCORE_GRPC_LISTEN", "127.0.0.1:0")]);
    let address = server.grpc_address();
    let archive = kitchen_capture();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let (states, last, ended_code) = runtime.block_on(async {
        let channel = tonic::transport::Channel::from_shared(format!("http://{address}"))
            .expect("uri")
            .connect()
            .await
            .expect("connect");
        let mut client = JobsClient::new(channel);
        // 1 MiB chunks; the first one names the scene and the parameters.
        let chunks: Vec<proto::CaptureChunk> = archive
            .chunks(1 << 20)
            .enumerate()
            .map(|(i, data)| proto::CaptureChunk {
                scene: if i == 0 { "kitchen".into() } else { String::new() },
                holdout_gap: (i == 0).then_some(2),
                data: data.to_vec(),
                ..Default::default()
            })
            .collect();
        let accepted = client
            .submit_capture(authorized(tokio_stream::iter(chunks)))
            .await
            .expect("SubmitCapture")
            .into_inner();
        assert_eq!(accepted.state, "queued");
        let record: Value = serde_json::from_str(&accepted.record_json).expect("record_json");
        assert_eq!(record["capture"]["mapping_frames"], 31);
        let mut watch = client
            .watch(authorized(proto::JobRequest { job: accepted.id.clone() }))
            .await
            .expect("Watch")
            .into_inner();
        let mut states = Vec::new();
        let mut last = None;
        while let Some(job) = watch.message().await.expect("a Watch message") {
            states.push(job.state.clone());
            last = Some(job);
        }
        let last = last.expect("Watch sent the job");
        let refused = client
            .cancel(authorized(proto::JobRequest { job: accepted.id.clone() }))
            .await
            .expect_err("an ended job cannot be cancelled");
        assert_eq!(refused.code(), tonic::Code::FailedPrecondition);
        let code = refused.metadata().get("ascore-code").and_then(|v| v.to_str().ok()).map(str::to_owned);
        let listed = client.list(authorized(proto::ListJobsRequest {})).await.expect("List").into_inner();
        assert_eq!(listed.jobs.len(), 1);
        (states, last, code)
    });
    assert_eq!(last.state, "done", "{last:?}");
    assert!(states.contains(&"running".to_owned()), "{states:?}");
    assert_eq!(ended_code.as_deref(), Some("job_ended"));
    assert_eq!(sha_of(&client(), &server, "kitchen").as_deref(), Some(last.sha256.as_str()));
}
