//! `ascore bench pnp`: the pose solver on `pnp-case-v1` cases (made by `shared/bench/pnp/make_cases.py`).
//!
//! Writes one JSON line per solve in the row schema of `shared/bench/pnp/tables.py`:
//! `{"id", "set", "ratio", "method", "time_ms", "ok", "rot_deg", "trans_cm", "num_inliers", "iterations"}`,
//! where `time_ms` is the wall time of [`estimate_absolute_pose`] alone (case loading excluded, single thread),
//! `rot_deg` the angle of `R_est^T R_gt` and `trans_cm` the distance between the camera centres; and, for
//! diagnosis, `stop`, `local_optimizations`, `refinement_iterations`, the estimated pose (`rotation_wxyz`,
//! `translation`) or the `reason` there is none. `tables.py` ignores the extra fields.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::geometry::{
    AbsolutePoseOptions, Camera, CameraFromWorld, DsacStarOptions, PoseMethod, PoseOutcome,
    estimate_absolute_pose,
};

/// One case file (fields this harness reads; `is_inlier` is analysis-only and never read).
#[derive(Debug, Deserialize)]
pub struct PnpCase {
    /// Case id, e.g. `dense_r0.05_007`.
    pub id: String,
    /// `dense` or `sparse`.
    pub set: String,
    /// Must be `pnp-case-v1`.
    pub format: String,
    /// Pinhole intrinsics (px).
    pub fx: f64,
    /// Focal length y (px).
    pub fy: f64,
    /// Principal point x (px).
    pub cx: f64,
    /// Principal point y (px).
    pub cy: f64,
    /// World-to-camera rotation, row-major.
    #[serde(rename = "R_gt")]
    pub rotation_gt: Vec<f64>,
    /// World-to-camera translation (m).
    #[serde(rename = "t_gt")]
    pub translation_gt: Vec<f64>,
    /// Nominal inlier ratio.
    pub inlier_ratio: f64,
    /// `[u, v, X, Y, Z]` rows.
    pub correspondences: Vec<[f64; 5]>,
}

#[derive(Debug, Deserialize)]
struct Manifest {
    cases: Vec<ManifestEntry>,
}

#[derive(Debug, Deserialize)]
struct ManifestEntry {
    id: String,
    file: String,
    set: String,
    inlier_ratio: f64,
}

/// One output row.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct BenchRow {
    /// Case id.
    pub id: String,
    /// Case set.
    pub set: String,
    /// Nominal inlier ratio.
    pub ratio: f64,
    /// Method name.
    pub method: String,
    /// Wall time of the solve (ms).
    pub time_ms: f64,
    /// Whether a pose was returned.
    pub ok: bool,
    /// Rotation error (deg), when ok.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rot_deg: Option<f64>,
    /// Camera-centre error (cm), when ok.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trans_cm: Option<f64>,
    /// Inliers of the returned pose.
    pub num_inliers: usize,
    /// Minimal samples drawn.
    pub iterations: usize,
    /// Why the sampling loop stopped.
    pub stop: String,
    /// Local optimisations run inside the loop.
    pub local_optimizations: usize,
    /// Iterations of the final refinement.
    pub refinement_iterations: usize,
    /// Estimated `camera_from_world` rotation as a unit quaternion (w, x, y, z), when ok.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rotation_wxyz: Option<[f64; 4]>,
    /// Estimated `camera_from_world` translation (m), when ok.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub translation: Option<[f64; 3]>,
    /// Why no pose was returned, when not ok.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// Which solvers to run, with their row names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BenchMethod {
    /// LO-RANSAC defaults: `ascore`.
    LoRansac,
    /// DSAC*-compatible mode: `ascore_dsacstar`.
    DsacStar,
}

impl BenchMethod {
    /// The row name.
    pub fn name(self) -> &'static str {
        match self {
            BenchMethod::LoRansac => "ascore",
            BenchMethod::DsacStar => "ascore_dsacstar",
        }
    }

    /// Parses a row name.
    pub fn parse(name: &str) -> Option<Self> {
        [BenchMethod::LoRansac, BenchMethod::DsacStar].into_iter().find(|m| m.name() == name)
    }
}

/// Settings of one benchmark run.
#[derive(Debug, Clone)]
pub struct PnpBenchConfig {
    /// Directory with `manifest.json` and the case files.
    pub cases: PathBuf,
    /// Output JSON-lines file.
    pub out: PathBuf,
    /// Methods to run.
    pub methods: Vec<BenchMethod>,
    /// Sets to include (`dense`, `sparse`); empty for all.
    pub sets: Vec<String>,
    /// Cases per (set, ratio); 0 for all.
    pub limit: usize,
    /// Inlier threshold (px).
    pub threshold_px: f64,
    /// Time budget per solve; `None` for the default.
    pub time_budget: Option<Duration>,
    /// RANSAC seed.
    pub seed: u64,
}

/// Reads a case file.
pub fn read_case(path: &Path) -> Result<PnpCase, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let case: PnpCase = serde_json::from_str(&text).map_err(|e| Error::format(path, e.to_string()))?;
    if case.format != "pnp-case-v1" || case.rotation_gt.len() != 9 || case.translation_gt.len() != 3 {
        return Err(Error::format(path, format!("not a pnp-case-v1 case (format {:?})", case.format)));
    }
    Ok(case)
}

/// Solves one case with one method and returns its row.
pub fn solve_case(
    case: &PnpCase,
    method: BenchMethod,
    options: &AbsolutePoseOptions,
) -> Result<BenchRow, Error> {
    let camera = Camera::pinhole(case.fx, case.fy, case.cx, case.cy)?;
    let pixels: Vec<Vector2<f64>> = case.correspondences.iter().map(|c| Vector2::new(c[0], c[1])).collect();
    let points: Vec<Vector3<f64>> =
        case.correspondences.iter().map(|c| Vector3::new(c[2], c[3], c[4])).collect();
    let truth = CameraFromWorld::try_from_matrix(
        Matrix3::from_row_slice(&case.rotation_gt),
        Vector3::from_row_slice(&case.translation_gt),
    )?;
    let mut options = options.clone();
    if method == BenchMethod::DsacStar {
        options.method = PoseMethod::DsacStar(DsacStarOptions::default());
    }
    let start = Instant::now();
    let outcome = estimate_absolute_pose(&camera, &pixels, &points, &options)?;
    let time_ms = start.elapsed().as_secs_f64() * 1e3;
    let stats = outcome.stats();
    let mut row = BenchRow {
        id: case.id.clone(),
        set: case.set.clone(),
        ratio: case.inlier_ratio,
        method: method.name().to_string(),
        time_ms,
        ok: false,
        rot_deg: None,
        trans_cm: None,
        num_inliers: 0,
        iterations: stats.ransac.iterations,
        local_optimizations: stats.ransac.local_optimizations,
        refinement_iterations: stats.refinement_iterations,
        stop: serde_json::to_value(stats.ransac.stop)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default(),
        reason: None,
        rotation_wxyz: None,
        translation: None,
    };
    match &outcome {
        PoseOutcome::Found(estimate) => {
            row.ok = true;
            row.rot_deg = Some(estimate.camera_from_world.rotation_angle_to(&truth).to_degrees());
            row.trans_cm =
                Some(100.0 * (estimate.camera_from_world.camera_center() - truth.camera_center()).norm());
            row.num_inliers = estimate.num_inliers;
            row.rotation_wxyz = Some(estimate.camera_from_world.quaternion_wxyz());
            row.translation = Some(estimate.camera_from_world.translation().into());
        }
        PoseOutcome::NotFound { reason, .. } => row.reason = Some(reason.to_string()),
    }
    Ok(row)
}

/// Runs the benchmark; returns the number of rows written.
pub fn run(config: &PnpBenchConfig) -> Result<usize, Error> {
    let manifest_path = config.cases.join("manifest.json");
    let manifest_text = std::fs::read_to_string(&manifest_path).map_err(|e| Error::io(&manifest_path, e))?;
    let manifest: Manifest =
        serde_json::from_str(&manifest_text).map_err(|e| Error::format(&manifest_path, e.to_string()))?;
    let mut options = AbsolutePoseOptions::default().with_threshold(config.threshold_px);
    options.ransac.seed = config.seed;
    if let Some(budget) = config.time_budget {
        options.ransac.max_duration = Some(budget);
    }
    options.validate()?;
    if config.methods.contains(&BenchMethod::DsacStar) {
        let dsac = AbsolutePoseOptions {
            method: PoseMethod::DsacStar(DsacStarOptions::default()),
            ..options.clone()
        };
        dsac.validate()?;
    }
    let io_out = |e| Error::io(&config.out, e);
    let out = File::create(&config.out).map_err(io_out)?;
    let mut out = BufWriter::new(out);
    let mut per_group: Vec<((String, u64), usize)> = Vec::new();
    let mut rows = 0;
    for entry in &manifest.cases {
        if !config.sets.is_empty() && !config.sets.contains(&entry.set) {
            continue;
        }
        let key = (entry.set.clone(), entry.inlier_ratio.to_bits());
        let count = match per_group.iter_mut().find(|(k, _)| *k == key) {
            Some((_, c)) => c,
            None => {
                per_group.push((key, 0));
                &mut per_group.last_mut().expect("just pushed").1
            }
        };
        *count += 1;
        if config.limit > 0 && *count > config.limit {
            continue;
        }
        let path = config.cases.join(&entry.file);
        let case = read_case(&path)?;
        if case.id != entry.id {
            return Err(Error::format(path, format!("id {} does not match the manifest", case.id)));
        }
        for &method in &config.methods {
            let row = solve_case(&case, method, &options).map_err(|e| match e {
                Error::Geometry(g) => Error::format(&path, g.to_string()),
                other => other,
            })?;
            let line = serde_json::to_string(&row).map_err(|e| Error::format(&config.out, e.to_string()))?;
            writeln!(out, "{line}").map_err(io_out)?;
            rows += 1;
        }
    }
    out.flush().map_err(io_out)?;
    Ok(rows)
}
