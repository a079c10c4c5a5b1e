//! The library's answers as `ascore.v1` messages: the same fields, names and meanings as the HTTP JSON.

use super::proto;
use crate::localize::Localization;
use crate::scene::SceneEntry;

/// The JSON name of a serde enum (`opencv`, `confident`, ...), the one HTTP sends.
fn json_name<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
}

fn pose(pose: &crate::localize::PoseJson) -> proto::Pose {
    proto::Pose { rotation_wxyz: pose.rotation_wxyz.to_vec(), translation: pose.translation.to_vec() }
}

impl From<&Localization> for proto::Localization {
    fn from(answer: &Localization) -> Self {
        let t = &answer.timings_ms;
        let solver = &answer.solver;
        Self {
            scene: answer.scene.clone(),
            mode: answer.mode.clone(),
            localized: answer.localized,
            reason: answer
                .reason
                .as_ref()
                .map(|r| proto::NotLocalizedReason { code: r.code.clone(), message: r.message.clone() }),
            axes: json_name(&answer.axes),
            world_from_camera: answer.world_from_camera.as_ref().map(pose),
            camera_from_world: answer.camera_from_world.as_ref().map(pose),
            camera_center: answer.camera_center.map(|c| c.to_vec()).unwrap_or_default(),
            correspondences: answer.correspondences as u64,
            inliers: answer.inliers as u64,
            inlier_ratio: answer.inlier_ratio,
            reprojection_rmse_px: answer.reprojection_rmse_px,
            confidence: answer.confidence,
            timings_ms: Some(proto::StageTimings {
                decode: t.decode,
                preprocess: t.preprocess,
                inference: t.inference,
                ransac: t.ransac,
                total: t.total,
            }),
            solver: Some(proto::SolverDiagnostics {
                iterations: solver.iterations as u64,
                local_optimizations: solver.local_optimizations as u64,
                refinement_iterations: solver.refinement_iterations as u64,
                stop_reason: json_name(&solver.stop_reason),
                threshold_px: solver.threshold_px,
            }),
        }
    }
}

/// A scene's summary (HTTP's `SceneSummary`).
pub fn summary(scene: &SceneEntry) -> proto::SceneSummary {
    let contract = &scene.contract;
    proto::SceneSummary {
        id: scene.id.to_string(),
        mode: contract.mode.clone(),
        input_width: contract.input.width as u64,
        input_height: contract.input.height as u64,
        parameters: contract.parameters,
        size_bytes: scene.info.size_bytes,
        sha256: scene.info.sha256.clone(),
        loaded_at: scene.loaded_at_rfc3339().unwrap_or_default(),
        backend: scene.backend.to_owned(),
        state: scene.state.label().to_owned(),
        embedded_encoder: contract
            .encoder
            .as_ref()
            .map(|e| proto::EncoderNotice { name: e.name.clone(), licence: e.licence.clone() }),
    }
}

/// A scene with its contract (HTTP's `SceneDetails`; the contract as JSON text).
pub fn details(scene: &SceneEntry) -> proto::SceneDetails {
    proto::SceneDetails { summary: Some(summary(scene)), contract_json: scene.contract.raw.to_string() }
}
