//! The evaluation protocol on the served pipeline (`ascore eval`): read a dataset's frames, localize each with
//! [`crate::localize::localize`] in process, compare with the true poses, summarise with the DSAC*/ACE
//! definitions (the same keys as the trainer's `evaluate`).
//!
//! Layouts in [`dataset`]; pictures in [`plots`]. Errors: translation = distance between camera centres (cm);
//! rotation = angle of R_est R_gt^T on the nearest rotations (deg). Thresholds strict (t < X cm and r < Y deg,
//! DSAC*/ACE) or, on request, inclusive (<=, A-SCoRe's code); medians the upper median (sorted[n / 2]); a frame
//! that is not localized counts as an infinite error. One unreadable frame is reported and counted, not fatal.

pub mod dataset;
pub mod plots;

use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use serde::Serialize;

use crate::Error;
use crate::geometry::Camera;
use crate::localize::{Localization, LocalizeOptions, PipelineConfig, localize};
use crate::model::SceneModel;

pub use dataset::{EvalFrame, Split, open_dataset};

/// Per-frame result.
#[derive(Debug, Clone, Serialize)]
pub struct FrameResult {
    /// Frame name.
    pub frame: String,
    /// Whether a pose was found.
    pub localized: bool,
    /// Camera-centre error in cm (null when not localized or unreadable).
    pub translation_cm: Option<f64>,
    /// Rotation error in degrees.
    pub rotation_deg: Option<f64>,
    /// Inliers of the pose.
    pub inliers: usize,
    /// Inlier ratio.
    pub inlier_ratio: f64,
    /// The answer's confidence.
    pub confidence: f64,
    /// Pipeline time in ms.
    pub ms: f64,
    /// True camera centre (world, m), when the pose file was read.
    pub true_center: Option<[f64; 3]>,
    /// Estimated camera centre, when localized.
    pub estimated_center: Option<[f64; 3]>,
    /// Why the frame could not be read, when it could not.
    pub error: Option<String>,
}

/// How a threshold is compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Thresholds {
    /// `error < threshold` (DSAC*, ACE).
    Strict,
    /// `error <= threshold` (A-SCoRe's evaluation code).
    Inclusive,
}

impl Thresholds {
    fn within(self, error: f64, threshold: f64) -> bool {
        match self {
            Thresholds::Strict => error < threshold,
            Thresholds::Inclusive => error <= threshold,
        }
    }
}

/// Keeps the frames whose number is in `numbers`.
pub fn select(frames: Vec<EvalFrame>, numbers: &[usize]) -> Result<Vec<EvalFrame>, Error> {
    let chosen: Vec<EvalFrame> =
        frames.into_iter().filter(|f| f.index.is_some_and(|i| numbers.contains(&i))).collect();
    if chosen.is_empty() {
        return Err(Error::InvalidRequest("--frames selects no frame of the dataset".into()));
    }
    Ok(chosen)
}

/// Parses `0-99,200-239,512` into frame numbers.
pub fn parse_frame_list(text: &str) -> Result<Vec<usize>, Error> {
    let mut frames = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || Error::InvalidRequest(format!("frame list item {part:?}: expected N or A-B"));
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                if b < a {
                    return Err(bad());
                }
                frames.extend(a..=b);
            }
            None => frames.push(part.parse().map_err(|_| bad())?),
        }
    }
    Ok(frames)
}

/// Reads a 4x4 camera-to-world pose (16 numbers, row-major).
pub fn read_pose(path: &Path) -> Result<Matrix4<f64>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let values: Result<Vec<f64>, _> = text.split_whitespace().map(str::parse).collect();
    match values {
        Ok(v) if v.len() == 16 && v.iter().all(|x| x.is_finite()) => Ok(Matrix4::from_row_slice(&v)),
        _ => Err(Error::format(path, "expected 16 finite numbers (a 4x4 camera-to-world matrix)")),
    }
}

fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    Rotation3::from_matrix(m).into_inner()
}

/// (translation cm, rotation deg) between an answer's world_from_camera and the true camera-to-world pose.
pub fn pose_errors(answer: &Localization, world_from_camera_gt: &Matrix4<f64>) -> Option<(f64, f64)> {
    let pose = answer.world_from_camera.as_ref()?;
    let [w, x, y, z] = pose.rotation_wxyz;
    let r_est = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
        .to_rotation_matrix()
        .into_inner();
    let t_est = Vector3::from(pose.translation);
    let r_gt = nearest_rotation(&world_from_camera_gt.fixed_view::<3, 3>(0, 0).into_owned());
    let t_gt = world_from_camera_gt.fixed_view::<3, 1>(0, 3).into_owned();
    let cos = (((r_est * r_gt.transpose()).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    Some(((t_est - t_gt).norm() * 100.0, cos.acos().to_degrees()))
}

/// Summary with the trainer's keys.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// Frames evaluated (unreadable ones included).
    pub frames: usize,
    /// Frames localized.
    pub localized: usize,
    /// Frames that could not be read.
    pub unreadable: usize,
    /// Upper median translation error (cm); null when more than half are not localized.
    pub median_translation_cm: Option<f64>,
    /// Upper median rotation error (deg).
    pub median_rotation_deg: Option<f64>,
    /// % within 5 cm and 5 deg.
    pub pct_5cm_5deg: f64,
    /// % within 2 cm and 2 deg.
    pub pct_2cm_2deg: f64,
    /// % within 10 cm and 5 deg.
    pub pct_10cm_5deg: f64,
    /// % within 1 cm and 1 deg.
    pub pct_1cm_1deg: f64,
    /// % not localized.
    pub pct_not_localized: f64,
    /// Median pipeline time (ms).
    pub median_ms: Option<f64>,
    /// 95th percentile pipeline time (ms).
    pub p95_ms: Option<f64>,
    /// Strict or inclusive thresholds.
    pub thresholds: Thresholds,
    /// The definitions used.
    pub definitions: String,
}

/// The nearest-rank `q` quantile (0 < q <= 1) of `sorted` (ascending, not empty): the smallest value with at least
/// a share q of the samples at or below it.
pub fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

fn upper_median(mut values: Vec<f64>) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    Some(values[values.len() / 2]).filter(|v| v.is_finite())
}

/// Summarises per-frame results (definitions in the module doc).
pub fn summarise(results: &[FrameResult], thresholds: Thresholds) -> Summary {
    let n = results.len();
    let err = |f: &FrameResult| {
        (f.translation_cm.unwrap_or(f64::INFINITY), f.rotation_deg.unwrap_or(f64::INFINITY))
    };
    let pct = |cm: f64, deg: f64| {
        let hits = results
            .iter()
            .filter(|f| f.localized && thresholds.within(err(f).0, cm) && thresholds.within(err(f).1, deg))
            .count();
        if n == 0 { 0.0 } else { 100.0 * hits as f64 / n as f64 }
    };
    let mut times: Vec<f64> = results.iter().filter(|f| f.error.is_none()).map(|f| f.ms).collect();
    times.sort_by(f64::total_cmp);
    let localized = results.iter().filter(|f| f.localized).count();
    Summary {
        frames: n,
        localized,
        unreadable: results.iter().filter(|f| f.error.is_some()).count(),
        median_translation_cm: upper_median(results.iter().map(|f| err(f).0).collect()),
        median_rotation_deg: upper_median(results.iter().map(|f| err(f).1).collect()),
        pct_5cm_5deg: pct(5.0, 5.0),
        pct_2cm_2deg: pct(2.0, 2.0),
        pct_10cm_5deg: pct(10.0, 5.0),
        pct_1cm_1deg: pct(1.0, 1.0),
        pct_not_localized: if n == 0 { 0.0 } else { 100.0 * (n - localized) as f64 / n as f64 },
        median_ms: times.get(times.len() / 2).copied(),
        p95_ms: (!times.is_empty())
            .then(|| times[((times.len() as f64 * 0.95).ceil() as usize).clamp(1, times.len()) - 1]),
        thresholds,
        definitions: format!(
            "{}; upper median (sorted[n//2]); frames that are not localized count as infinite error; median null \
             when more than half are not localized",
            match thresholds {
                Thresholds::Strict => "DSAC*/ACE: strict thresholds (t < X cm and r < Y deg)",
                Thresholds::Inclusive => "A-SCoRe: inclusive thresholds (t <= X cm and r <= Y deg)",
            }
        ),
    }
}

/// Localizes one frame; an unreadable image or pose is recorded in the result, not returned as an error.
pub fn evaluate_frame(
    scene_name: &str,
    model: &SceneModel,
    frame: &EvalFrame,
    camera: Option<&Camera>,
    config: &PipelineConfig,
) -> FrameResult {
    let camera = camera.unwrap_or(&frame.camera);
    let mut result = FrameResult {
        frame: frame.name.clone(),
        localized: false,
        translation_cm: None,
        rotation_deg: None,
        inliers: 0,
        inlier_ratio: 0.0,
        confidence: 0.0,
        ms: 0.0,
        true_center: None,
        estimated_center: None,
        error: None,
    };
    let outcome = read_pose(&frame.pose).and_then(|gt| {
        let bytes = std::fs::read(&frame.image).map_err(|e| Error::io(&frame.image, e))?;
        let answer = localize(scene_name, model, &bytes, camera, &LocalizeOptions::default(), config)?;
        Ok((gt, answer))
    });
    match outcome {
        Ok((gt, answer)) => {
            result.localized = answer.localized;
            result.inliers = answer.inliers;
            result.inlier_ratio = answer.inlier_ratio;
            result.confidence = answer.confidence;
            result.ms = answer.timings_ms.total;
            result.true_center = Some([gt[(0, 3)], gt[(1, 3)], gt[(2, 3)]]);
            result.estimated_center = answer.camera_center;
            if let Some((cm, deg)) = pose_errors(&answer, &gt) {
                result.translation_cm = Some(cm);
                result.rotation_deg = Some(deg);
            }
        }
        Err(error) => result.error = Some(format!("error[{}]: {error}", error.code())),
    }
    result
}

/// The per-frame CSV.
pub fn csv(results: &[FrameResult]) -> String {
    let mut out = String::from(
        "frame,translation_cm,rotation_deg,inliers,inlier_ratio,confidence,localized,ms,error\n",
    );
    let opt = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_default();
    for f in results {
        out.push_str(&format!(
            "{},{},{},{},{:.4},{:.4},{},{:.3},{}\n",
            f.frame,
            opt(f.translation_cm),
            opt(f.rotation_deg),
            f.inliers,
            f.inlier_ratio,
            f.confidence,
            f.localized,
            f.ms,
            f.error.as_deref().unwrap_or("").replace([',', '\n'], ";")
        ));
    }
    out
}

/// The served pipeline against the trainer's Python `evaluate` on the same model and frames.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Frames present in both reports.
    pub frames: usize,
    /// Our summary over those frames.
    pub ours: Summary,
    /// The trainer's summary over those frames, recomputed with the same definitions.
    pub trainer: Summary,
    /// Our median pipeline time (decode to pose), ms.
    pub our_median_ms: Option<f64>,
    /// The trainer's median of inference + PnP (its decode and preprocessing are not timed), ms.
    pub trainer_median_ms: Option<f64>,
    /// `our_median_ms / trainer_median_ms`: below 1 the served pipeline is faster.
    pub time_ratio: Option<f64>,
}

/// Compares per-frame results with a trainer `evaluate` report (its JSON), matching frames by name.
pub fn compare(
    results: &[FrameResult],
    trainer: &serde_json::Value,
    thresholds: Thresholds,
) -> Result<Comparison, Error> {
    let theirs = trainer["frames"]
        .as_array()
        .ok_or_else(|| Error::InvalidRequest("trainer report has no frames".into()))?;
    // The trainer times each frame's inference and PnP; `ascore eval --json` has `ms` instead. Without the check
    // our own report was read as the trainer's, with 0.0 ms rows and a ratio that meant nothing.
    if let Some(frame) = theirs.iter().find(|f| !(f["inference_ms"].is_number() && f["pnp_ms"].is_number())) {
        return Err(Error::InvalidRequest(format!(
            "not an `ascore-train evaluate --json` report: frame {} has no inference_ms and pnp_ms (an `ascore \
             eval --json` report cannot be compared with itself)",
            frame["frame"].as_str().unwrap_or("?")
        )));
    }
    let by_name: std::collections::HashMap<&str, &serde_json::Value> =
        theirs.iter().filter_map(|f| f["frame"].as_str().map(|n| (n, f))).collect();
    let mut ours = Vec::new();
    let mut trainer_results = Vec::new();
    let mut trainer_ms = Vec::new();
    for result in results.iter().filter(|r| r.error.is_none()) {
        let Some(frame) = by_name.get(result.frame.as_str()) else { continue };
        ours.push(result.clone());
        let ms = frame["inference_ms"].as_f64().unwrap_or(0.0) + frame["pnp_ms"].as_f64().unwrap_or(0.0);
        trainer_ms.push(ms);
        trainer_results.push(FrameResult {
            frame: result.frame.clone(),
            localized: frame["localized"].as_bool().unwrap_or(false),
            translation_cm: frame["translation_cm"].as_f64(),
            rotation_deg: frame["rotation_deg"].as_f64(),
            inliers: frame["inliers"].as_u64().unwrap_or(0) as usize,
            inlier_ratio: 0.0,
            confidence: 0.0,
            ms,
            true_center: None,
            estimated_center: None,
            error: None,
        });
    }
    if ours.is_empty() {
        return Err(Error::InvalidRequest(
            "the trainer report shares no frame name with this evaluation".into(),
        ));
    }
    let (ours_summary, trainer_summary) =
        (summarise(&ours, thresholds), summarise(&trainer_results, thresholds));
    let time_ratio = match (ours_summary.median_ms, trainer_summary.median_ms) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    };
    Ok(Comparison {
        frames: ours.len(),
        our_median_ms: ours_summary.median_ms,
        trainer_median_ms: trainer_summary.median_ms,
        ours: ours_summary,
        trainer: trainer_summary,
        time_ratio,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(cm: Option<f64>, deg: Option<f64>) -> FrameResult {
        FrameResult {
            frame: "f".into(),
            localized: cm.is_some(),
            translation_cm: cm,
            rotation_deg: deg,
            inliers: 10,
            inlier_ratio: 0.5,
            confidence: 0.5,
            ms: 10.0,
            true_center: None,
            estimated_center: None,
            error: None,
        }
    }

    #[test]
    fn summary_from_known_errors_uses_strict_thresholds_and_the_upper_median() {
        let results = [
            result(Some(1.0), Some(0.5)),
            result(Some(5.0), Some(1.0)), // exactly 5 cm: not within 5 cm (strict)
            result(Some(3.0), Some(4.0)),
            result(None, None),
        ];
        let s = summarise(&results, Thresholds::Strict);
        assert_eq!((s.frames, s.localized), (4, 3));
        assert_eq!(s.median_translation_cm, Some(5.0), "upper median of 1, 3, 5, inf");
        assert_eq!(s.median_rotation_deg, Some(4.0));
        assert_eq!(
            (s.pct_5cm_5deg, s.pct_2cm_2deg, s.pct_10cm_5deg, s.pct_not_localized),
            (50.0, 25.0, 75.0, 25.0)
        );
        let mostly_lost = [result(None, None), result(None, None), result(Some(1.0), Some(1.0))];
        assert_eq!(summarise(&mostly_lost, Thresholds::Strict).median_translation_cm, None);
        let inclusive = summarise(&results, Thresholds::Inclusive);
        assert!((inclusive.pct_5cm_5deg - 75.0).abs() < 1e-12, "exactly 5 cm counts when inclusive");
    }

    /// Regression (issue 20): `--compare` given `ascore eval`'s own JSON printed 0.0 ms rows and a ratio that
    /// meant nothing; it is refused with a message naming the expected report.
    #[test]
    fn compare_refuses_a_report_that_is_not_the_trainers() {
        let ours = serde_json::json!({"frames": [{"frame": "f", "localized": true, "translation_cm": 1.0, "ms": 40.0}]});
        let error = compare(&[result(Some(1.0), Some(1.0))], &ours, Thresholds::Strict).expect_err("refused");
        assert_eq!(error.code(), "invalid_request");
        assert!(error.to_string().contains("ascore-train evaluate"), "{error}");
        let trainer = serde_json::json!({"frames": [{"frame": "f", "localized": true, "translation_cm": 2.0,
            "rotation_deg": 1.0, "inliers": 9, "inference_ms": 10.0, "pnp_ms": 2.0}]});
        let comparison =
            compare(&[result(Some(1.0), Some(1.0))], &trainer, Thresholds::Strict).expect("compared");
        assert_eq!(comparison.trainer_median_ms, Some(12.0));
    }

    #[test]
    fn frame_lists_parse_and_bad_ones_are_refused() {
        assert_eq!(parse_frame_list("3,5-7").expect("valid"), [3, 5, 6, 7]);
        for bad in ["x", "5-3", "1-"] {
            assert_eq!(parse_frame_list(bad).expect_err(bad).code(), "invalid_request");
        }
    }
}
