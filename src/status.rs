//! What the built-in status page shows (`GET /v1/status`): per scene, counts of answered queries since the
//! scene was loaded and an in-memory ring of its last answers (outcome, confidence, latency and, when
//! localized, the camera centre; never an image), with the scene's mapping cameras, all seen from above
//! ([`crate::geometry::PlanView`]).
//!
//! The ring holds at most `recent_answers` entries per scene (`0` keeps none: no camera position is then held
//! in memory, and the page shows counts only). A scene's ring is dropped when the scene is deleted or
//! replaced: the positions of the old map mean nothing in a new one.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::geometry::PlanView;
use crate::localize::Localization;
use crate::model::Contract;

/// Most answers a ring may hold per scene (bounds the memory at about 1 MB per scene).
pub const MAX_RECENT_ANSWERS: usize = 10_000;

/// One answer as the ring keeps it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Answer {
    at_unix_ms: u64,
    localized: bool,
    confidence: f64,
    total_ms: f64,
    camera_center: Option<[f64; 3]>,
}

#[derive(Debug, Default)]
struct SceneRecord {
    localized: u64,
    not_localized: u64,
    errors: u64,
    ring: VecDeque<Answer>,
}

/// The counts and rings of every scene, behind one mutex (held for a push or a copy, microseconds).
#[derive(Debug)]
pub struct RecentAnswers {
    capacity: usize,
    scenes: Mutex<HashMap<String, SceneRecord>>,
}

fn unix_ms(time: SystemTime) -> u64 {
    time.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

impl RecentAnswers {
    /// Rings of `capacity` answers per scene (at most [`MAX_RECENT_ANSWERS`]; 0: counts only).
    pub fn new(capacity: usize) -> Self {
        Self { capacity: capacity.min(MAX_RECENT_ANSWERS), scenes: Mutex::default() }
    }

    /// Answers kept per scene.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    fn with_scene<T>(&self, scene: &str, f: impl FnOnce(&mut SceneRecord) -> T) -> T {
        // A panic while the lock was held left plain counters and a ring: still consistent enough to show.
        let mut scenes = self.scenes.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        f(scenes.entry(scene.to_owned()).or_default())
    }

    /// Counts an answered query and keeps it in the scene's ring.
    pub fn record(&self, answer: &Localization, at: SystemTime) {
        let entry = Answer {
            at_unix_ms: unix_ms(at),
            localized: answer.localized,
            confidence: answer.confidence,
            total_ms: answer.timings_ms.total,
            camera_center: answer.camera_center.filter(|_| answer.localized),
        };
        let capacity = self.capacity;
        self.with_scene(&answer.scene, |record| {
            *(if entry.localized { &mut record.localized } else { &mut record.not_localized }) += 1;
            if capacity > 0 {
                if record.ring.len() == capacity {
                    record.ring.pop_front();
                }
                record.ring.push_back(entry);
            }
        });
    }

    /// Counts a query of `scene` that ended in an error (bad image, timeout, overload).
    pub fn record_error(&self, scene: &str) {
        self.with_scene(scene, |record| record.errors += 1);
    }

    /// Forgets a deleted or replaced scene.
    pub fn forget(&self, scene: &str) {
        self.scenes.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).remove(scene);
    }

    fn snapshot(&self, scene: &str) -> (u64, u64, u64, Vec<Answer>) {
        let scenes = self.scenes.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        scenes.get(scene).map_or((0, 0, 0, Vec::new()), |r| {
            (r.localized, r.not_localized, r.errors, r.ring.iter().copied().collect())
        })
    }
}

/// Latency percentiles in milliseconds over the ring's answers (nearest rank).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct LatencyPercentiles {
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
}

/// The nearest-rank percentiles of `values` (unsorted), or `None` when there are none.
fn percentiles(values: &mut [f64]) -> Option<LatencyPercentiles> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let rank = |q: f64| crate::eval::nearest_rank(values, q);
    Some(LatencyPercentiles { p50: rank(0.50), p95: rank(0.95), p99: rank(0.99) })
}

/// The view from above that positions are given in.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct PlanFrame {
    /// World point at plan (0, 0), metres.
    pub origin: [f64; 3],
    /// World direction of plan +u (unit).
    pub u_axis: [f64; 3],
    /// World direction of plan +v (unit); `up x u_axis`.
    pub v_axis: [f64; 3],
    /// World direction the plan is seen along, pointing up (unit).
    pub up: [f64; 3],
    /// `mapping_cameras`: up from the contract's mapping cameras, or `principal_axes` of their positions
    /// (handedness arbitrary), or `world_xz` when the contract lists no mapping cameras (the world's x-z plane,
    /// up = -y, 7-Scenes' and OpenCV's convention).
    pub source: String,
}

/// One of the last answers.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RecentAnswer {
    /// When it was answered, milliseconds since the Unix epoch.
    pub at_unix_ms: u64,
    /// Whether a pose was found.
    pub localized: bool,
    /// The answer's confidence.
    pub confidence: f64,
    /// Time inside the pipeline, milliseconds.
    pub total_ms: f64,
    /// Camera centre in the world frame, metres, when localized.
    pub camera_center: Option<[f64; 3]>,
    /// The camera centre in plan coordinates `(u, v)`, metres, when localized.
    pub plan_uv: Option<[f64; 2]>,
}

/// Answers over the ring's window.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RecentSummary {
    /// Answers in the ring.
    pub answers: usize,
    /// Share of them localized; null when the ring is empty.
    pub localized_ratio: Option<f64>,
    /// Latency percentiles over them; null when the ring is empty.
    pub latency_ms: Option<LatencyPercentiles>,
}

/// One scene on the status page.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SceneStatus {
    /// Scene id.
    pub id: String,
    /// `dense` or `sparse`.
    pub mode: String,
    /// `loaded` or `on_store` (the memory budget: its next query loads it).
    pub state: String,
    /// Network input width in pixels.
    pub input_width: usize,
    /// Network input height in pixels.
    pub input_height: usize,
    /// The accuracy recorded in the scene's contract (the trainer's held-out evaluation), verbatim; null
    /// when the file records none.
    #[schema(value_type = Option<Object>)]
    pub accuracy: Option<serde_json::Value>,
    /// Queries answered with a pose since the scene was loaded.
    pub localized: u64,
    /// Queries answered without a pose.
    pub not_localized: u64,
    /// Queries that ended in an error.
    pub errors: u64,
    /// The ring's answers (oldest first) and their summary.
    pub recent: Vec<RecentAnswer>,
    /// Summary of `recent`.
    pub recent_summary: RecentSummary,
    /// The view from above.
    pub plan: PlanFrame,
    /// The mapping cameras in plan coordinates `(u, v)`, metres (empty when the contract lists none).
    pub mapping_cameras_uv: Vec<[f64; 2]>,
}

/// The status page's data.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct StatusReport {
    /// This server's version.
    pub version: String,
    /// Seconds since the server started.
    pub uptime_s: f64,
    /// Answers kept per scene (`recent_answers`; 0: none).
    pub recent_capacity: usize,
    /// Registered scenes, by id.
    pub scenes: Vec<SceneStatus>,
}

fn plan_of(contract: &Contract) -> (PlanView, &'static str) {
    let world_xz = || {
        let plan = PlanView {
            origin: nalgebra::Vector3::zeros(),
            u_axis: nalgebra::Vector3::x(),
            v_axis: nalgebra::Vector3::z(),
            up: -nalgebra::Vector3::y(),
        };
        (plan, "world_xz")
    };
    match contract.mapping_cameras.as_ref().map(|cameras| (cameras.plan, cameras.up)) {
        Some((Some(plan), Some(_))) => (plan, "mapping_cameras"),
        Some((Some(plan), None)) => (plan, "principal_axes"),
        _ => world_xz(),
    }
}

impl RecentAnswers {
    /// The page's data for one scene.
    /// `state` is the scene's `loaded` or `on_store`.
    pub fn scene_status(&self, id: &str, state: &str, contract: &Contract) -> SceneStatus {
        let (localized, not_localized, errors, ring) = self.snapshot(id);
        let (plan, source) = plan_of(contract);
        let recent: Vec<RecentAnswer> = ring
            .iter()
            .map(|a| RecentAnswer {
                at_unix_ms: a.at_unix_ms,
                localized: a.localized,
                confidence: a.confidence,
                total_ms: a.total_ms,
                camera_center: a.camera_center,
                plan_uv: a.camera_center.map(|c| plan.project(c)),
            })
            .collect();
        let answered = recent.len();
        let recent_summary = RecentSummary {
            answers: answered,
            localized_ratio: (answered > 0)
                .then(|| recent.iter().filter(|a| a.localized).count() as f64 / answered as f64),
            latency_ms: percentiles(&mut recent.iter().map(|a| a.total_ms).collect::<Vec<_>>()),
        };
        let mapping_cameras_uv = contract
            .mapping_cameras
            .as_ref()
            .map(|c| c.positions.iter().map(|p| plan.project(*p)).collect())
            .unwrap_or_default();
        SceneStatus {
            id: id.to_owned(),
            mode: contract.mode.clone(),
            state: state.to_owned(),
            input_width: contract.input.width,
            input_height: contract.input.height,
            accuracy: contract.raw.get("accuracy").filter(|a| !a.is_null()).cloned(),
            localized,
            not_localized,
            errors,
            recent,
            recent_summary,
            plan: PlanFrame {
                origin: plan.origin.into(),
                u_axis: plan.u_axis.into(),
                v_axis: plan.v_axis.into(),
                up: plan.up.into(),
                source: source.into(),
            },
            mapping_cameras_uv,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answer(scene: &str, localized: bool, x: f64) -> Localization {
        use crate::localize::{AxisConvention, SolverDiagnostics, StageTimings};
        Localization {
            scene: scene.into(),
            mode: "dense".into(),
            localized,
            reason: None,
            axes: AxisConvention::Opencv,
            world_from_camera: None,
            camera_from_world: None,
            camera_center: Some([x, 0.0, 0.0]),
            correspondences: 300,
            inliers: 100,
            inlier_ratio: 1.0 / 3.0,
            reprojection_rmse_px: None,
            confidence: 0.5,
            timings_ms: StageTimings { total: x, ..StageTimings::default() },
            solver: SolverDiagnostics {
                iterations: 1,
                local_optimizations: 0,
                refinement_iterations: 0,
                stop_reason: crate::geometry::StopReason::Confident,
                threshold_px: 10.0,
            },
        }
    }

    #[test]
    fn the_ring_keeps_the_last_answers_per_scene_and_counts_them_all() {
        let recent = RecentAnswers::new(3);
        for i in 0..5 {
            recent.record(&answer("a", i % 2 == 0, f64::from(i)), UNIX_EPOCH);
        }
        recent.record(&answer("b", true, 9.0), UNIX_EPOCH);
        recent.record_error("a");
        let (localized, not_localized, errors, ring) = recent.snapshot("a");
        assert_eq!((localized, not_localized, errors), (3, 2, 1));
        assert_eq!(ring.iter().map(|a| a.total_ms).collect::<Vec<_>>(), [2.0, 3.0, 4.0]);
        // A pose is kept for localized answers only: a refused one is not a position.
        assert_eq!(ring[1].camera_center, None);
        recent.forget("a");
        assert_eq!(recent.snapshot("a").0, 0);
        assert_eq!(recent.snapshot("b").3.len(), 1);
        let off = RecentAnswers::new(0);
        off.record(&answer("a", true, 1.0), UNIX_EPOCH);
        assert_eq!((off.snapshot("a").0, off.snapshot("a").3.len()), (1, 0));
    }

    #[test]
    fn nearest_rank_percentiles() {
        let mut values: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let p = percentiles(&mut values).expect("values");
        assert_eq!((p.p50, p.p95, p.p99), (50.0, 95.0, 99.0));
        let p = percentiles(&mut [7.0]).expect("one value");
        assert_eq!((p.p50, p.p99), (7.0, 7.0));
        assert!(percentiles(&mut []).is_none());
    }
}
