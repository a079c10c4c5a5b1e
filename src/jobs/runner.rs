//! The worker seam: what runs a job's check and mapping ([`JobRunner`]), and its one implementation, the trainer
//! as a local child process ([`LocalTrainer`]). Another runner (a Kubernetes Job on a GPU node that reads the
//! capture from shared storage and writes the scene file back) implements the same three calls; the queue, the
//! states, the API and the registration stay as they are (README, "Capture jobs").

use std::fs;
use std::io::{BufRead, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::record::{JobParams, MappingMethod, Progress};
use crate::Error;

/// What a run is given: the capture folder, the job's work folder (the scene file and the logs go there) and the
/// parameters.
#[derive(Debug, Clone, Copy)]
pub struct RunSpec<'a> {
    /// The extracted capture.
    pub capture: &'a Path,
    /// The job's work folder (exists, emptied of a previous attempt's files).
    pub work: &'a Path,
    /// What was asked.
    pub params: &'a JobParams,
    /// Longest run.
    pub time_budget: Duration,
}

/// The counts a capture check reports (the trainer's `check --json`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
pub struct CheckedCapture {
    /// The layout read.
    pub layout: String,
    /// Frames.
    pub frames: usize,
    /// Frames to map.
    pub mapping_frames: usize,
    /// Frames to hold out.
    pub heldout_frames: usize,
}

/// Why a run produced no scene file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunFailure {
    /// `DELETE /v1/jobs/{job}` stopped it.
    Cancelled,
    /// It ran past its time budget and was stopped.
    TimeBudget(Duration),
    /// The mapping stopped with an error (the trainer's message).
    Failed(String),
}

/// Runs jobs. Calls block (the queue calls them on a thread of their own) and must return promptly once `cancel`
/// is set.
pub trait JobRunner: Send + Sync + std::fmt::Debug + 'static {
    /// Checks an extracted capture before the job is accepted: `Err(InvalidCapture)` with a message for the
    /// client when the capture cannot be mapped.
    fn check(&self, capture: &Path, work: &Path, params: &JobParams) -> Result<CheckedCapture, Error>;

    /// Maps the capture; the scene file on success. `progress` is called with each progress line.
    fn run(
        &self,
        spec: &RunSpec<'_>,
        cancel: &AtomicBool,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<PathBuf, RunFailure>;

    /// Stops what a previous server process left running for the job whose work folder is `work` (the server was
    /// killed during a run), before the job is run again or failed.
    fn stop_leftover(&self, work: &Path);
}

/// The trainer (`ascore-train`) as a child process of the server: `check` and `map` with the job's capture and
/// parameters, in the job's work folder, in a process group of its own (so that a cancel stops whatever the
/// trainer started), stdout and stderr to `work/log.txt`, progress from `work/progress.jsonl`.
#[derive(Debug, Clone)]
pub struct LocalTrainer {
    /// The trainer command as words.
    pub command: Vec<String>,
    /// The frozen encoder's weights.
    pub encoder: PathBuf,
    /// Torch threads (`--threads`); `None`: the trainer's default.
    pub threads: Option<usize>,
}

/// Longest a capture check may take (it reads every pose and image header; 500 frames take 0.3 s).
const CHECK_TIMEOUT: Duration = Duration::from_secs(120);
/// How often a run's process, progress file and cancel flag are looked at.
const POLL: Duration = Duration::from_millis(200);
/// Time the trainer gets after SIGTERM (it removes its partial files) before the group is killed.
const TERM_GRACE: Duration = Duration::from_secs(5);
/// The trainer's prefix of a refusal on stderr (`ascore-train: error: ...`, exit status 2).
const TRAINER_ERROR: &str = "ascore-train: error: ";

/// Files a run writes in its work folder.
const LOG_FILE: &str = "log.txt";
const PROGRESS_FILE: &str = "progress.jsonl";
const PID_FILE: &str = "pid";
/// The scene file a successful run leaves.
pub const SCENE_FILE: &str = "scene.onnx";

impl LocalTrainer {
    fn command(&self, work: &Path) -> Result<Command, Error> {
        let (program, args) =
            self.command.split_first().ok_or_else(|| Error::Config("jobs_trainer is empty".into()))?;
        let mut command = Command::new(program);
        command.args(args).current_dir(work).stdin(Stdio::null());
        #[cfg(unix)]
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        Ok(command)
    }

    fn map_args(&self, spec: &RunSpec<'_>) -> Vec<String> {
        let params = spec.params;
        let mut args: Vec<String> = vec!["map".into(), "--method".into(), params.method.label().into()];
        let path = |p: &Path| p.to_string_lossy().into_owned();
        args.extend(["--dataset".into(), path(spec.capture), "--encoder".into(), path(&self.encoder)]);
        args.extend(["--out".into(), path(&spec.work.join(SCENE_FILE))]);
        args.extend(["--json".into(), path(&spec.work.join("heldout.json"))]);
        args.extend(["--progress-jsonl".into(), path(&spec.work.join(PROGRESS_FILE))]);
        args.extend([
            "--holdout".into(),
            "auto".into(),
            "--holdout-gap".into(),
            params.holdout_gap.to_string(),
        ]);
        // The server holds the gate (the job's minimum, `below_min_accuracy`): the trainer writes the file whatever
        // its held-out accuracy, which its contract records.
        args.extend(["--min-accuracy".into(), "0".into()]);
        if let (MappingMethod::Regression, Some(minutes)) = (params.method, params.minutes) {
            args.extend(["--minutes".into(), minutes.to_string()]);
        }
        if let Some(threads) = self.threads {
            args.extend(["--threads".into(), threads.to_string()]);
        }
        args
    }
}

/// The trainer's refusal in `stderr` (its last `ascore-train: error:` line), with the server's folders taken out
/// of it (a client sees paths inside its capture, not where the server keeps it).
fn trainer_refusal(stderr: &str, capture: &Path) -> Option<String> {
    let line = stderr.lines().rev().find_map(|line| line.strip_prefix(TRAINER_ERROR))?;
    let mut folder = capture.to_string_lossy().into_owned();
    folder.push('/');
    Some(line.replace(&folder, "").replace(capture.to_string_lossy().as_ref(), "(capture)"))
}

fn tail(text: &str, lines: usize) -> String {
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// How a process group is asked to stop.
#[derive(Debug, Clone, Copy)]
enum Stop {
    /// SIGTERM: the trainer may clean up.
    Ask,
    /// SIGKILL.
    Force,
}

/// Signals the process group `group` (the trainer and what it started).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn signal_group(group: u32, stop: Stop) {
    let Ok(group) = i32::try_from(group) else { return };
    if group <= 1 {
        return; // never "every process" (-1) or the caller's own group (0)
    }
    let signal = match stop {
        Stop::Ask => libc::SIGTERM,
        Stop::Force => libc::SIGKILL,
    };
    #[allow(unsafe_code)]
    // SAFETY: kill(2) takes two integers and touches no memory of this process; a group that no longer exists
    // gives ESRCH, which is ignored.
    unsafe {
        libc::kill(-group, signal);
    }
}

/// Elsewhere only the direct child is stopped (`Child::kill`).
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn signal_group(_group: u32, _stop: Stop) {}

/// SIGTERM to the group, up to [`TERM_GRACE`] for the child to exit, then SIGKILL; reaps the child.
fn stop(child: &mut Child) {
    signal_group(child.id(), Stop::Ask);
    let deadline = Instant::now() + TERM_GRACE;
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    signal_group(child.id(), Stop::Force);
    let _ = child.kill();
    let _ = child.wait();
}

/// Reads the whole lines added to the progress file since `offset`.
fn read_progress(path: &Path, offset: &mut u64, progress: &mut dyn FnMut(Progress)) {
    let Ok(mut file) = fs::File::open(path) else { return };
    if file.seek(SeekFrom::Start(*offset)).is_err() {
        return;
    }
    let mut reader = std::io::BufReader::new(&mut file);
    let mut line = String::new();
    while let Ok(n) = reader.read_line(&mut line) {
        if n == 0 || !line.ends_with('\n') {
            break; // a line still being written is read whole next time
        }
        *offset += n as u64;
        if let Ok(record) = serde_json::from_str::<Progress>(&line) {
            progress(record);
        }
        line.clear();
    }
}

fn read_log(path: &Path) -> String {
    let mut text = String::new();
    if let Ok(mut file) = fs::File::open(path) {
        let _ = file.read_to_string(&mut text);
    }
    text
}

fn failure_of(status: ExitStatus, log: &str, capture: &Path) -> RunFailure {
    RunFailure::Failed(
        trainer_refusal(log, capture).unwrap_or_else(|| {
            format!("the trainer exited with {status}; its last lines:\n{}", tail(log, 5))
        }),
    )
}

impl JobRunner for LocalTrainer {
    fn check(&self, capture: &Path, work: &Path, params: &JobParams) -> Result<CheckedCapture, Error> {
        let report = work.join("check.json");
        let mut command = self.command(work)?;
        command.args(["check", "--method", params.method.label(), "--holdout", "auto"]);
        command.args(["--holdout-gap", &params.holdout_gap.to_string()]);
        command.arg("--dataset").arg(capture).arg("--json").arg(&report);
        let log = work.join("check.log");
        let out = fs::File::create(&log).map_err(|e| Error::io(&log, e))?;
        let err = out.try_clone().map_err(|e| Error::io(&log, e))?;
        let mut child =
            command.stdout(out).stderr(err).spawn().map_err(|e| {
                Error::Internal(format!("cannot start the trainer {:?}: {e}", self.command[0]))
            })?;
        let started = Instant::now();
        let status = loop {
            if let Some(status) = child.try_wait().map_err(|e| Error::Internal(e.to_string()))? {
                break status;
            }
            if started.elapsed() > CHECK_TIMEOUT {
                stop(&mut child);
                return Err(Error::Internal(format!("the capture check took more than {CHECK_TIMEOUT:?}")));
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let text = read_log(&log);
        if !status.success() {
            return Err(match trainer_refusal(&text, capture) {
                Some(message) if status.code() == Some(2) => Error::InvalidCapture(message),
                _ => Error::Internal(format!("the capture check exited with {status}: {}", tail(&text, 5))),
            });
        }
        let json = fs::read_to_string(&report).map_err(|e| Error::io(&report, e))?;
        serde_json::from_str(&json).map_err(|e| Error::format(&report, e.to_string()))
    }

    fn run(
        &self,
        spec: &RunSpec<'_>,
        cancel: &AtomicBool,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<PathBuf, RunFailure> {
        let log_path = spec.work.join(LOG_FILE);
        let progress_path = spec.work.join(PROGRESS_FILE);
        let failed = |e: std::io::Error| RunFailure::Failed(format!("cannot start the trainer: {e}"));
        let _ = fs::remove_file(&progress_path);
        let _ = fs::remove_file(spec.work.join(SCENE_FILE));
        let out = fs::File::create(&log_path).map_err(failed)?;
        let err = out.try_clone().map_err(failed)?;
        let mut command = self.command(spec.work).map_err(|e| RunFailure::Failed(e.to_string()))?;
        command.args(self.map_args(spec)).stdout(out).stderr(err);
        let mut child = command.spawn().map_err(failed)?;
        // A server killed during the run finds the group to stop here when it starts again.
        let _ = fs::write(spec.work.join(PID_FILE), child.id().to_string());
        let started = Instant::now();
        let mut offset = 0;
        let outcome = loop {
            read_progress(&progress_path, &mut offset, progress);
            match child.try_wait() {
                Ok(Some(status)) => break Ok(status),
                Ok(None) => {}
                Err(e) => break Err(RunFailure::Failed(format!("cannot wait for the trainer: {e}"))),
            }
            if cancel.load(Ordering::SeqCst) {
                stop(&mut child);
                break Err(RunFailure::Cancelled);
            }
            if started.elapsed() > spec.time_budget {
                stop(&mut child);
                break Err(RunFailure::TimeBudget(spec.time_budget));
            }
            std::thread::sleep(POLL);
        };
        let _ = fs::remove_file(spec.work.join(PID_FILE));
        read_progress(&progress_path, &mut offset, progress);
        let status = outcome?;
        let scene = spec.work.join(SCENE_FILE);
        if status.success() && scene.is_file() {
            Ok(scene)
        } else {
            Err(failure_of(status, &read_log(&log_path), spec.capture))
        }
    }

    fn stop_leftover(&self, work: &Path) {
        let Some(pid) =
            fs::read_to_string(work.join(PID_FILE)).ok().and_then(|t| t.trim().parse::<u32>().ok())
        else {
            return;
        };
        // Only a process still working in this job's folder is ours: a pid can be reused after a reboot.
        let ours =
            fs::read_link(format!("/proc/{pid}/cwd")).is_ok_and(|cwd| Some(cwd) == work.canonicalize().ok());
        if ours {
            tracing::warn!(pid, work = %work.display(), "stopping a mapping run left by the previous server process");
            signal_group(pid, Stop::Force);
        }
        let _ = fs::remove_file(work.join(PID_FILE));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trainers_refusal_is_read_without_the_servers_folders() {
        let capture = Path::new("/var/lib/ascore/jobs/job-1/capture");
        let stderr = "map: 3/10 frames\nascore-train: error: /var/lib/ascore/jobs/job-1/capture/frame-000001.pose.txt: \
                      pose has non-finite values\n";
        assert_eq!(
            trainer_refusal(stderr, capture).as_deref(),
            Some("frame-000001.pose.txt: pose has non-finite values")
        );
        assert_eq!(trainer_refusal("Traceback ...\n", capture), None);
    }

    #[test]
    fn progress_lines_are_read_whole_and_once() {
        let dir = std::env::temp_dir().join(format!("ascore-progress-{}", std::process::id()));
        fs::create_dir_all(&dir).expect("temp folder");
        let path = dir.join("p.jsonl");
        fs::write(&path, "{\"stage\":\"encode\",\"done\":1,\"total\":4}\n{\"stage\":\"enc").expect("write");
        let (mut seen, mut offset) = (Vec::new(), 0);
        read_progress(&path, &mut offset, &mut |p| seen.push(p.done));
        assert_eq!(seen, [1.0]);
        let mut file = fs::OpenOptions::new().append(true).open(&path).expect("open");
        std::io::Write::write_all(&mut file, b"ode\",\"done\":2,\"total\":4}\n").expect("append");
        read_progress(&path, &mut offset, &mut |p| seen.push(p.done));
        assert_eq!(seen, [1.0, 2.0]);
        fs::remove_dir_all(&dir).expect("clean up");
    }
}
