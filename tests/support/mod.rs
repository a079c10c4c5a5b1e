//! Shared by the black-box test binaries: the `ascore` binary as a child process on a loopback port, its memory
//! read from /proc, and the shared RedKitchen frames.
#![allow(dead_code)] // Each test binary uses its own part.

use std::io::Read;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The admin token the servers of the tests are started with.
pub const ADMIN_TOKEN: &str = "test-admin-token-0123456789";

/// The crate's root.
pub fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The bundled dense demo scene.
pub fn demo_model() -> Vec<u8> {
    std::fs::read(manifest_dir().join("models/redkitchen.onnx"))
        .expect("the bundled demo scene models/redkitchen.onnx")
}

/// A shared RedKitchen frame's colour JPEG.
pub fn frame_jpeg(index: usize) -> Vec<u8> {
    let path =
        manifest_dir().join(format!("../shared/data/7scenes-redkitchen/frames/frame-{index:06}.color.jpg"));
    std::fs::read(path).expect("shared RedKitchen frame")
}

/// The numbers of a JSON array (an answer's pose, centre or coordinates); panics naming `what` otherwise.
pub fn json_f64s(value: &serde_json::Value, what: &str) -> Vec<f64> {
    let values = value.as_array().unwrap_or_else(|| panic!("{what}: not an array: {value}"));
    values.iter().map(|v| v.as_f64().unwrap_or_else(|| panic!("{what}: not a number: {v}"))).collect()
}

/// An answer's pose (`rotation_wxyz`, `translation`) as a rotation matrix and a translation.
pub fn pose_from_json(pose: &serde_json::Value) -> (nalgebra::Matrix3<f64>, nalgebra::Vector3<f64>) {
    let q = json_f64s(&pose["rotation_wxyz"], "rotation");
    let t = json_f64s(&pose["translation"], "translation");
    let rotation =
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    (rotation.to_rotation_matrix().into_inner(), nalgebra::Vector3::new(t[0], t[1], t[2]))
}

/// (translation error cm, rotation error deg) of an answer's world_from_camera against the truth, with the
/// trainer's definitions (camera centres; angle of R_est R_gt^T on the nearest rotations).
pub fn pose_error(answer: &serde_json::Value, world_from_camera_gt: &nalgebra::Matrix4<f64>) -> (f64, f64) {
    let (r_est, t_est) = pose_from_json(&answer["world_from_camera"]);
    let r_gt = world_from_camera_gt.fixed_view::<3, 3>(0, 0).into_owned();
    let r_gt = nalgebra::Rotation3::from_matrix(&r_gt).into_inner();
    let t_gt = world_from_camera_gt.fixed_view::<3, 1>(0, 3).into_owned();
    let cos = (((r_est * r_gt.transpose()).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    ((t_est - t_gt).norm() * 100.0, cos.acos().to_degrees())
}

/// A localize form for a 7-Scenes colour frame: the JPEG and the Kinect colour intrinsics (f = 525, centre
/// 320, 240).
pub fn kinect_form(jpeg: Vec<u8>) -> reqwest::blocking::multipart::Form {
    use reqwest::blocking::multipart;
    multipart::Form::new()
        .part(
            "image",
            multipart::Part::bytes(jpeg).file_name("frame.jpg").mime_str("image/jpeg").expect("mime"),
        )
        .text("fx", "525")
        .text("fy", "525")
        .text("cx", "320")
        .text("cy", "240")
}

/// The `ascore` binary as a child process, its address read from its log; SIGKILLed on drop if still running.
pub struct ServerProcess {
    child: Child,
    /// Where it listens.
    pub address: SocketAddr,
    log: Arc<Mutex<String>>,
}

impl ServerProcess {
    /// Starts `ascore serve` on 127.0.0.1:0 over `scenes` with the admin token and `env` (`ASCORE_*` settings).
    pub fn start(scenes: &Path, env: &[(&str, &str)]) -> Self {
        Self::spawn(Some(scenes), env)
    }

    /// Starts it on its default scenes folder (no `--scenes`), in the checkout, with `env`.
    pub fn start_on_default_scenes(env: &[(&str, &str)]) -> Self {
        Self::spawn(None, env)
    }

    fn spawn(scenes: Option<&Path>, env: &[(&str, &str)]) -> Self {
        let mut command = Command::new(env!("CARGO_BIN_EXE_ascore"));
        command.args(["serve", "--listen", "127.0.0.1:0"]);
        if let Some(scenes) = scenes {
            command.arg("--scenes").arg(scenes);
        }
        command
            .current_dir(manifest_dir())
            .env_remove("ASCORE_SCENES")
            .env("ASCORE_ADMIN_TOKEN", ADMIN_TOKEN)
            .env("ASCORE_LOG", "info")
            .env_remove("NO_COLOR")
            .stderr(Stdio::piped());
        for (key, value) in env {
            command.env(key, value);
        }
        let mut child = command.spawn().expect("spawn ascore serve");
        let mut stderr = child.stderr.take().expect("stderr");
        let log = Arc::new(Mutex::new(String::new()));
        let (sender, receiver) = std::sync::mpsc::channel();
        let kept = log.clone();
        std::thread::spawn(move || {
            let mut line = String::new();
            let mut byte = [0u8; 1];
            while stderr.read(&mut byte).map(|n| n == 1).unwrap_or(false) {
                line.push(byte[0] as char);
                if line.ends_with('\n') {
                    // The HTTP listener's line; with ASCORE_GRPC_LISTEN the gRPC one ("serving gRPC") may come first.
                    if let Some(rest) =
                        line.split("address=").nth(1).filter(|_| !line.contains("serving gRPC"))
                    {
                        let address: String = rest.chars().take_while(|c| !c.is_whitespace()).collect();
                        let _ = sender.send(address);
                    }
                    kept.lock().expect("log").push_str(&line);
                    line.clear();
                }
            }
        });
        let address = receiver.recv_timeout(Duration::from_secs(60)).expect("server printed its address");
        let address = address.trim_end_matches(|c: char| !c.is_ascii_digit()).parse().expect("address");
        Self { child, address, log }
    }

    /// The gRPC address it logged ("serving gRPC address=..."; with `ASCORE_GRPC_LISTEN`), waited for.
    pub fn grpc_address(&self) -> String {
        let started = Instant::now();
        loop {
            let log = self.log();
            let found = log.lines().find(|line| line.contains("serving gRPC")).and_then(|line| {
                let rest = line.split("address=").nth(1)?;
                Some(
                    rest.chars()
                        .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                        .collect::<String>(),
                )
            });
            if let Some(address) = found {
                return address;
            }
            assert!(started.elapsed() < Duration::from_secs(20), "no gRPC address in the log: {log}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// `http://ADDRESS{path}`.
    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.address)
    }

    /// What the server logged so far.
    pub fn log(&self) -> String {
        self.log.lock().expect("log").clone()
    }

    fn status_kib(&self, field: &str) -> u64 {
        let status =
            std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("/proc status");
        status
            .lines()
            .find_map(|l| l.strip_prefix(field))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or_else(|| panic!("{field} in /proc/PID/status"))
    }

    /// Resident memory now, in MiB.
    pub fn rss_mib(&self) -> f64 {
        self.status_kib("VmRSS:") as f64 / 1024.0
    }

    /// Peak resident memory since the last [`reset_peak`](Self::reset_peak), in MiB.
    pub fn peak_rss_mib(&self) -> f64 {
        self.status_kib("VmHWM:") as f64 / 1024.0
    }

    /// Resets the peak to the current resident memory (Linux: `5` to /proc/PID/clear_refs).
    pub fn reset_peak(&self) {
        std::fs::write(format!("/proc/{}/clear_refs", self.child.id()), "5").expect("reset VmHWM");
    }

    /// Runs `work` and returns its result with how far the peak resident memory rose above the memory before
    /// it, in MiB.
    pub fn peak_growth_mib<T>(&self, work: impl FnOnce() -> T) -> (T, f64) {
        self.reset_peak();
        let before = self.rss_mib();
        let result = work();
        (result, self.peak_rss_mib() - before)
    }

    /// Whether the process is still running.
    pub fn alive(&mut self) -> bool {
        self.child.try_wait().expect("try_wait").is_none()
    }

    /// Sends SIGTERM.
    pub fn terminate(&self) {
        let status =
            Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().expect("kill");
        assert!(status.success(), "kill -TERM");
    }

    /// Waits up to `timeout` for the process to exit; the time it took, or `None`.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<Duration> {
        let started = Instant::now();
        while started.elapsed() < timeout {
            if !self.alive() {
                return Some(started.elapsed());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// SIGKILL and reap.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        if self.alive() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
