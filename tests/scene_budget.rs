//! Issue 15's memory budget, black box: a real server on loopback with `max_loaded_scenes` 1 and two scenes.
//! Queries alternating between them all succeed (each loads its scene and evicts the other), the listing shows
//! which is loaded, the metrics count loads and evictions, and resident memory stays within one scene's
//! footprint of where it was after the first loads (an evicted model is freed); deleting scenes frees theirs. A
//! scene file that cannot be read when a query loads it is a 503 `store_unavailable`.

use std::time::Duration;

use reqwest::blocking::Client;
use serde_json::Value;

mod support;

use support::{ADMIN_TOKEN, ServerProcess, demo_model, frame_jpeg, kinect_form};

const SCENES: [&str; 2] = ["kitchen-a", "kitchen-b"];

fn client() -> Client {
    Client::builder().timeout(Duration::from_secs(60)).build().expect("client")
}

fn two_scenes() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    for id in SCENES {
        std::fs::write(dir.path().join(format!("{id}.onnx")), demo_model()).expect("scene file");
    }
    dir
}

fn states(client: &Client, server: &ServerProcess) -> Vec<(String, String, bool)> {
    let list: Value = client.get(server.url("/v1/scenes")).send().expect("list").json().expect("json");
    list["scenes"]
        .as_array()
        .expect("scenes")
        .iter()
        .map(|s| {
            let id = s["id"].as_str().expect("id").to_owned();
            (id, s["state"].as_str().expect("state").to_owned(), s["loaded_at"].is_string())
        })
        .collect()
}

fn localize(client: &Client, server: &ServerProcess, scene: &str, frame: usize) -> Value {
    let response = client
        .post(server.url(&format!("/v1/scenes/{scene}/localize")))
        .multipart(kinect_form(frame_jpeg(frame)))
        .send()
        .expect("localize");
    let status = response.status().as_u16();
    let body: Value = response.json().expect("json");
    assert_eq!(status, 200, "{scene}: {body}");
    body
}

fn metric<T: std::str::FromStr>(client: &Client, server: &ServerProcess, line_start: &str) -> T {
    let text = client.get(server.url("/metrics")).send().expect("metrics").text().expect("text");
    text.lines()
        .find_map(|l| l.strip_prefix(line_start).and_then(|v| v.trim().parse().ok()))
        .unwrap_or_else(|| panic!("{line_start} in /metrics"))
}

fn rss_report(name: &str, value: f64) {
    eprintln!("SCENE_BUDGET {name} = {value:.1} MiB");
}

/// Resident memory may rise this far above the server's with one scene loaded (after the first query) while
/// queries keep reloading: the allocator's fragmentation, which reaches its level (18-27 MiB over, measured on the
/// demo, whose loaded model takes about 8.5 MiB) in one step and stays there. Without
/// `malloc_trim` resident memory grew about 0.8 MiB per reload instead.
const MARGIN_MIB: f64 = 32.0;
/// The median rise of resident memory per round (two reloads) over the last 100 queries may not exceed this: no
/// memory is kept per reload. A median, because the allocator's level is reached in one step (a new malloc arena,
/// 15-24 MiB at once) whose round varies from run to run (measured at rounds 10, 50 and 70 of 100): a peak-based
/// plateau check failed whenever the step came after round 50, while a leak raises every round (1.6 MiB per
/// round without `malloc_trim`).
const MAX_MEDIAN_RISE_PER_ROUND_MIB: f64 = 0.4;

#[test]
fn with_room_for_one_scene_alternating_queries_all_succeed_and_memory_stays_bounded() {
    let scenes = two_scenes();
    let server =
        ServerProcess::start(scenes.path(), &[("ASCORE_MAX_LOADED_SCENES", "1"), ("ASCORE_WORKERS", "1")]);
    let client = client();
    let loaded = |id: &str| (id.to_owned(), "loaded".to_owned(), true);
    let on_store = |id: &str| (id.to_owned(), "on_store".to_owned(), false);
    // At start the first scene in id order fits; the other waits on the store.
    assert_eq!(states(&client, &server), [loaded(SCENES[0]), on_store(SCENES[1])]);
    let frames = [60, 260, 460, 660, 860];
    let rounds: u64 = 100; // 200 queries, each after the first a reload
    let (mut warm, mut peak) = (0.0, 0.0_f64);
    let mut rss_by_round = Vec::new();
    for round in 0..rounds {
        for (k, id) in SCENES.iter().enumerate() {
            let answer = localize(&client, &server, id, frames[(round as usize + k) % frames.len()]);
            assert_eq!(answer["scene"], *id);
            if round % 10 == 0 {
                let other = SCENES[1 - k];
                let expected =
                    if k == 0 { [loaded(id), on_store(other)] } else { [on_store(other), loaded(id)] };
                assert_eq!(states(&client, &server), expected);
            }
        }
        let rss = server.rss_mib();
        if round % 10 == 0 {
            eprintln!("SCENE_BUDGET rss_after_round_{round} = {rss:.1} MiB");
        }
        if round == 0 {
            warm = rss;
        }
        rss_by_round.push(rss);
        peak = peak.max(rss);
    }
    let after = server.rss_mib();
    rss_report("rss_after_first_2_loads", warm);
    rss_report("rss_peak_over_200_queries", peak);
    let mut rises: Vec<f64> =
        rss_by_round[rss_by_round.len() / 2..].windows(2).map(|pair| pair[1] - pair[0]).collect();
    rises.sort_by(f64::total_cmp);
    let median_rise = rises[rises.len() / 2];
    rss_report("rss_median_rise_per_round_over_the_last_100_queries", median_rise);
    rss_report("rss_after_200_queries", after);
    // Every query after the first loaded its scene and evicted the other.
    let loads = 2 * rounds - 1;
    assert_eq!(metric::<u64>(&client, &server, "ascore_scene_evictions_total "), loads);
    let b = "ascore_scene_load_seconds_count{scene=\"kitchen-b\"} ";
    assert_eq!(metric::<u64>(&client, &server, b), rounds);
    let b_sum: f64 = metric(&client, &server, "ascore_scene_load_seconds_sum{scene=\"kitchen-b\"} ");
    eprintln!("SCENE_BUDGET mean_reload_ms = {:.1} (this test's build)", b_sum / rounds as f64 * 1e3);
    assert_eq!(metric::<u64>(&client, &server, "ascore_scenes_loaded "), 1);
    assert_eq!(metric::<u64>(&client, &server, "ascore_scenes_registered "), 2);
    assert!(peak - warm < MARGIN_MIB, "RSS rose from {warm:.1} to {peak:.1} MiB over 200 queries");
    assert!(
        median_rise < MAX_MEDIAN_RISE_PER_ROUND_MIB,
        "RSS kept rising over the last 100 queries: {median_rise:.2} MiB per round (median)"
    );
}

#[test]
fn a_byte_budget_counts_file_sizes_and_an_upload_evicts_the_least_recently_used() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("kitchen-a.onnx"), demo_model()).expect("scene file");
    let budget = (demo_model().len() + 1000).to_string();
    let server = ServerProcess::start(dir.path(), &[("ASCORE_MAX_LOADED_BYTES", budget.as_str())]);
    let client = client();
    let put = client
        .put(server.url("/v1/scenes/kitchen-b"))
        .bearer_auth(ADMIN_TOKEN)
        .body(demo_model())
        .send()
        .expect("upload");
    assert_eq!(put.status().as_u16(), 201);
    let body: Value = put.json().expect("json");
    assert_eq!(body["state"], "loaded");
    let expect = |a: &str, b: &str| {
        let got: Vec<String> = states(&client, &server).into_iter().map(|(_, state, _)| state).collect();
        assert_eq!(got, [a, b]);
    };
    expect("on_store", "loaded");
    let status: Value = client.get(server.url("/v1/status")).send().expect("status").json().expect("json");
    let shown: Vec<&str> = status["scenes"]
        .as_array()
        .expect("scenes")
        .iter()
        .map(|s| s["state"].as_str().expect("state"))
        .collect();
    assert_eq!(shown, ["on_store", "loaded"], "the status page shows the same states");
    localize(&client, &server, "kitchen-a", 60);
    expect("loaded", "on_store");
    // Deleting the loaded scene leaves the other where it is; its next query loads it.
    let delete =
        client.delete(server.url("/v1/scenes/kitchen-a")).bearer_auth(ADMIN_TOKEN).send().expect("delete");
    assert_eq!(delete.status().as_u16(), 204);
    assert_eq!(states(&client, &server), [("kitchen-b".to_owned(), "on_store".to_owned(), false)]);
    localize(&client, &server, "kitchen-b", 260);
    assert_eq!(states(&client, &server), [("kitchen-b".to_owned(), "loaded".to_owned(), true)]);
}

#[test]
fn deleting_scenes_frees_their_memory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ids: Vec<String> = (0..6).map(|i| format!("kitchen-{i}")).collect();
    for id in &ids {
        std::fs::write(dir.path().join(format!("{id}.onnx")), demo_model()).expect("scene file");
    }
    let server = ServerProcess::start(dir.path(), &[("ASCORE_WORKERS", "1")]);
    let client = client();
    for id in &ids {
        localize(&client, &server, id, 60);
    }
    let loaded = server.rss_mib();
    for id in &ids[1..] {
        let delete = client.delete(server.url(&format!("/v1/scenes/{id}"))).bearer_auth(ADMIN_TOKEN).send();
        assert_eq!(delete.expect("delete").status().as_u16(), 204);
    }
    localize(&client, &server, &ids[0], 260);
    let after = server.rss_mib();
    rss_report("rss_6_scenes_loaded", loaded);
    rss_report("rss_after_deleting_5", after);
    let per_scene = (loaded - after) / 5.0;
    rss_report("rss_freed_per_deleted_scene", per_scene);
    assert!(per_scene > 0.5 * demo_model().len() as f64 / 1048576.0, "{loaded:.1} -> {after:.1} MiB");
}

#[test]
fn a_scene_file_that_cannot_be_read_when_a_query_loads_it_is_a_503_store_unavailable_not_a_500() {
    let dir = two_scenes();
    let server = ServerProcess::start(dir.path(), &[("ASCORE_MAX_LOADED_SCENES", "1")]);
    let client = client();
    // kitchen-a is loaded at start and kitchen-b waits on the store. Its file then cannot be read (a directory in
    // its place: to a read, what a failing shared volume looks like).
    let file = dir.path().join("kitchen-b.onnx");
    std::fs::remove_file(&file).expect("remove");
    std::fs::create_dir(&file).expect("a directory in its place");
    let response = client
        .post(server.url("/v1/scenes/kitchen-b/localize"))
        .multipart(kinect_form(frame_jpeg(60)))
        .send()
        .expect("localize");
    let status = response.status().as_u16();
    let content_type = response.headers()["content-type"].to_str().expect("ascii").to_owned();
    let body: Value = response.json().expect("json");
    assert_eq!((status, body["code"].as_str()), (503, Some("store_unavailable")), "{body}");
    assert_eq!(content_type, "application/problem+json");
    // The loaded scene is still served, and once the file is back the next query loads it.
    localize(&client, &server, "kitchen-a", 60);
    std::fs::remove_dir(&file).expect("remove the directory");
    std::fs::write(&file, demo_model()).expect("the file back");
    localize(&client, &server, "kitchen-b", 60);
}
