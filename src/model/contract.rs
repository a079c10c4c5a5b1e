//! The model contract: JSON under the ONNX metadata key `ascore.contract`, written by the trainer's `export`
//! (training/src/ascore_train/export.py documents every field) and checked here before a model is served.
//!
//! The server relies on these fields; anything else in the JSON (architecture, training summary, accuracy) is
//! kept verbatim and shown by `GET /v1/scenes/{scene}`.

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::geometry::PlanView;

/// ONNX metadata key holding the contract.
pub const CONTRACT_KEY: &str = "ascore.contract";
/// The contract format this server reads.
pub const CONTRACT_FORMAT: &str = "ascore-scene-v1";
/// Largest input side accepted, in pixels (a plan is built at this size; keeps memory bounded).
const MAX_INPUT_SIDE_PX: usize = 2048;
/// The only stride and cell-centre convention the server implements: cell (i, j) is pixel (8j+4, 8i+4).
const STRIDE: usize = 8;
const CELL_CENTRE: &str = "8j+4,8i+4";
const NORMALISATION: &str = "x/255*2-1";
/// Most keypoints a sparse contract may ask for (the paper's SuperPoint setting is 4096).
const MAX_KEYPOINTS: usize = 16_384;
/// Most mapping camera positions a contract may list (the trainer writes at most 2000).
const MAX_MAPPING_CAMERAS: usize = 20_000;
/// Longest descriptor a sparse contract may declare (the paper's models use 256 and 512); with
/// [`MAX_KEYPOINTS`] it bounds the head's input at 64 MiB.
const MAX_DESCRIPTOR_DIM: usize = 1024;

/// The network input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputSpec {
    /// Input tensor name.
    pub name: String,
    /// Fixed input height in pixels (a multiple of the stride).
    pub height: usize,
    /// Fixed input width in pixels (a multiple of the stride).
    pub width: usize,
    /// Channels: 1 (grayscale).
    pub channels: usize,
    /// Pixel normalisation; only `x/255*2-1` is implemented.
    pub normalisation: String,
}

/// The network output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputSpec {
    /// Output tensor name.
    pub name: String,
    /// `[1, 3, height / stride, width / stride]`.
    pub shape: Vec<usize>,
    /// Units of the coordinates: `m`.
    pub units: String,
    /// Frame of the coordinates: `world` (the dataset's frame).
    pub frame: String,
}

/// The keypoint detector of a sparse scene: a graph output holding the detector's scores after non-maximum
/// suppression and thresholding (zero elsewhere), and the rule that turns them into keypoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorSpec {
    /// `harris` (the only detector the trainer exports).
    pub kind: String,
    /// Score threshold (applied in the graph; recorded here).
    pub threshold: f64,
    /// Non-maximum suppression radius in input pixels (applied in the graph).
    pub nms_radius_px: usize,
    /// Most keypoints per image; also the head's batch size.
    pub max_keypoints: usize,
    /// Pixels next to the border without keypoints (applied in the graph).
    pub border_px: usize,
    /// Name of the `[1, 1, H, W]` scores output.
    pub output: String,
}

/// The descriptor map of a sparse scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeaturesSpec {
    /// Output name.
    pub name: String,
    /// `[1, D, H / stride, W / stride]`.
    pub shape: Vec<usize>,
    /// `l2_per_cell`.
    pub normalisation: String,
}

/// The per-keypoint head of a sparse scene: its input takes `max_keypoints` descriptors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadSpec {
    /// Input name.
    pub input: String,
    /// `[max_keypoints, D]`.
    pub shape: Vec<usize>,
}

/// What a sparse scene adds to the contract.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseSpec {
    /// The detector.
    pub detector: DetectorSpec,
    /// The descriptor map.
    pub features: FeaturesSpec,
    /// The head.
    pub head: HeadSpec,
}

impl SparseSpec {
    /// Descriptor length D.
    pub fn descriptor_dim(&self) -> usize {
        self.features.shape[1]
    }
}

/// A pretrained encoder whose weights a scene file embeds (`architecture.encoder`, written by the trainer's
/// lookup and frozen-encoder mapping): third-party weights under their own licence, which the file carries in
/// `architecture.encoder.licence_text`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct EncoderNotice {
    /// The encoder, e.g. `ALIKE-n`.
    pub name: String,
    /// Its licence, e.g. `BSD-3-Clause`.
    pub licence: String,
}

/// Where the scene's mapping frames were taken (`mapping_cameras`, written by the trainer's `map` and
/// `annotate`): camera centres in the world frame, metres, and the cameras' mean up direction, for the status
/// page's view from above. Optional: files exported before it have none.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct MappingCameras {
    /// `world`.
    pub frame: String,
    /// `m`.
    pub units: String,
    /// The mean of the mapping cameras' up vectors (minus their OpenCV y axes), world frame.
    pub up: Option<[f64; 3]>,
    /// Camera centres, world frame, metres.
    pub positions: Vec<[f64; 3]>,
    /// The view from above of these positions, fitted once when the contract is read; `None` when they span no
    /// plane.
    #[serde(skip)]
    pub plan: Option<PlanView>,
}

/// The fields of the contract the server uses, validated; `raw` keeps the whole JSON.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// `dense` (coordinates for every cell) or `sparse` (coordinates at detected keypoints).
    pub mode: String,
    /// Network input.
    pub input: InputSpec,
    /// Output stride in pixels (8).
    pub stride: usize,
    /// Network output (dense: `[1, 3, H / 8, W / 8]`; sparse: the head's `[max_keypoints, 3]`).
    pub output: OutputSpec,
    /// Detector, descriptor map and head of a sparse scene.
    pub sparse: Option<SparseSpec>,
    /// Parameter count from `architecture.parameters`, when present.
    pub parameters: Option<u64>,
    /// The embedded pretrained encoder, when the scene has one (`architecture.encoder`).
    pub encoder: Option<EncoderNotice>,
    /// Where the mapping frames were taken, when the file records it.
    pub mapping_cameras: Option<MappingCameras>,
    /// The contract as embedded in the file.
    pub raw: serde_json::Value,
}

#[derive(Deserialize)]
struct RawContract {
    format: String,
    mode: String,
    input: InputSpec,
    stride: usize,
    cell_centre: String,
    output: OutputSpec,
    scene_offset_applied: String,
    detector: Option<DetectorSpec>,
    features: Option<FeaturesSpec>,
    head: Option<HeadSpec>,
    mapping_cameras: Option<MappingCameras>,
}

/// Checks the sparse sections against the input size and each other.
fn sparse_spec(c: &RawContract) -> Result<SparseSpec, Error> {
    let invalid = |message: String| Err(Error::InvalidContract(message));
    let (Some(detector), Some(features), Some(head)) =
        (c.detector.clone(), c.features.clone(), c.head.clone())
    else {
        return invalid("a sparse contract needs detector, features and head".into());
    };
    if detector.kind != "harris" {
        return invalid(format!(
            "detector {:?}; the server reads the trainer's \"harris\" scores",
            detector.kind
        ));
    }
    if detector.max_keypoints == 0 || detector.max_keypoints > MAX_KEYPOINTS {
        return invalid(format!("max_keypoints {} must be in 1..={MAX_KEYPOINTS}", detector.max_keypoints));
    }
    let (h, w) = (c.input.height, c.input.width);
    let dim = features.shape.get(1).copied().unwrap_or(0);
    if features.shape != [1, dim, h / STRIDE, w / STRIDE] || dim == 0 || dim > MAX_DESCRIPTOR_DIM {
        return invalid(format!(
            "features shape {:?}, expected [1, D, {}, {}] with 1 <= D <= {MAX_DESCRIPTOR_DIM}",
            features.shape,
            h / STRIDE,
            w / STRIDE
        ));
    }
    if features.normalisation != "l2_per_cell" {
        return invalid(format!(
            "features normalisation {:?}; expected \"l2_per_cell\"",
            features.normalisation
        ));
    }
    if head.shape != [detector.max_keypoints, dim] {
        return invalid(format!("head shape {:?}, expected [{}, {dim}]", head.shape, detector.max_keypoints));
    }
    if c.output.shape != [detector.max_keypoints, 3] {
        return invalid(format!(
            "output shape {:?}, expected [{}, 3]",
            c.output.shape, detector.max_keypoints
        ));
    }
    Ok(SparseSpec { detector, features, head })
}

/// The positions are finite world coordinates in metres, and not too many.
fn check_mapping_cameras(cameras: &MappingCameras) -> Result<(), Error> {
    let invalid = |message: String| Err(Error::InvalidContract(message));
    if cameras.frame != "world" || cameras.units != "m" {
        return invalid(format!(
            "mapping_cameras in {:?} and frame {:?}; expected \"m\" and \"world\"",
            cameras.units, cameras.frame
        ));
    }
    if cameras.positions.len() > MAX_MAPPING_CAMERAS {
        return invalid(format!(
            "mapping_cameras lists {} positions, at most {MAX_MAPPING_CAMERAS}",
            cameras.positions.len()
        ));
    }
    let finite = |p: &[f64; 3]| p.iter().all(|c| c.is_finite());
    if !cameras.positions.iter().all(finite) || !cameras.up.as_ref().is_none_or(finite) {
        return invalid("mapping_cameras holds a non-finite coordinate".into());
    }
    Ok(())
}

impl Contract {
    /// Parses and checks the contract JSON.
    pub fn from_json(json: &str) -> Result<Self, Error> {
        let invalid = |message: String| Err(Error::InvalidContract(message));
        let raw: serde_json::Value =
            serde_json::from_str(json).map_err(|e| Error::InvalidContract(format!("not JSON: {e}")))?;
        let c: RawContract = serde_json::from_value(raw.clone())
            .map_err(|e| Error::InvalidContract(format!("missing or mistyped field: {e}")))?;
        if c.format != CONTRACT_FORMAT {
            return invalid(format!("format {:?}, this server reads {CONTRACT_FORMAT:?}", c.format));
        }
        if c.mode != "dense" && c.mode != "sparse" {
            return invalid(format!("mode {:?}; the server serves dense and sparse scenes", c.mode));
        }
        if c.stride != STRIDE || c.cell_centre != CELL_CENTRE {
            return invalid(format!(
                "stride {} with cell centre {:?}; the server implements stride {STRIDE} with {CELL_CENTRE:?}",
                c.stride, c.cell_centre
            ));
        }
        let (h, w) = (c.input.height, c.input.width);
        if h == 0
            || w == 0
            || h % STRIDE != 0
            || w % STRIDE != 0
            || h > MAX_INPUT_SIDE_PX
            || w > MAX_INPUT_SIDE_PX
        {
            return invalid(format!(
                "input {w}x{h} must be positive multiples of {STRIDE}, at most {MAX_INPUT_SIDE_PX}"
            ));
        }
        if c.input.channels != 1 || c.input.normalisation != NORMALISATION {
            return invalid(format!(
                "input with {} channels and normalisation {:?}; the server feeds 1 channel, {NORMALISATION:?}",
                c.input.channels, c.input.normalisation
            ));
        }
        let sparse = if c.mode == "sparse" { Some(sparse_spec(&c)?) } else { None };
        let expected_shape = [1, 3, h / STRIDE, w / STRIDE];
        if sparse.is_none() && c.output.shape != expected_shape {
            return invalid(format!("output shape {:?}, expected {expected_shape:?}", c.output.shape));
        }
        if c.output.units != "m" || c.output.frame != "world" {
            return invalid(format!(
                "output in {:?} and frame {:?}; expected \"m\" and \"world\"",
                c.output.units, c.output.frame
            ));
        }
        if c.scene_offset_applied != "in_graph" {
            return invalid(format!(
                "scene_offset_applied {:?}; the server expects the offset inside the graph (\"in_graph\")",
                c.scene_offset_applied
            ));
        }
        let parameters = raw.pointer("/architecture/parameters").and_then(serde_json::Value::as_u64);
        let encoder = match raw.pointer("/architecture/encoder") {
            None => None,
            Some(value) => Some(serde_json::from_value(value.clone()).map_err(|e| {
                Error::InvalidContract(format!("architecture.encoder needs a name and a licence: {e}"))
            })?),
        };
        let mapping_cameras = match c.mapping_cameras {
            None => None,
            Some(mut cameras) => {
                check_mapping_cameras(&cameras)?;
                cameras.plan = PlanView::fit(&cameras.positions, cameras.up);
                Some(cameras)
            }
        };
        Ok(Self {
            mode: c.mode,
            input: c.input,
            stride: c.stride,
            output: c.output,
            sparse,
            parameters,
            encoder,
            mapping_cameras,
            raw,
        })
    }

    /// Output grid size in cells: (rows, columns).
    pub fn cells_hw(&self) -> (usize, usize) {
        (self.input.height / self.stride, self.input.width / self.stride)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contract_json() -> serde_json::Value {
        serde_json::json!({
            "format": "ascore-scene-v1", "mode": "dense", "stride": 8, "cell_centre": "8j+4,8i+4",
            "input": {"name": "image", "height": 120, "width": 160, "channels": 1, "normalisation": "x/255*2-1"},
            "output": {"name": "scene_coordinates", "shape": [1, 3, 15, 20], "units": "m", "frame": "world"},
            "scene_offset": [0.1, 0.2, 0.3], "scene_offset_applied": "in_graph",
            "architecture": {"parameters": 841507}
        })
    }

    #[test]
    fn reads_the_trainers_contract() {
        let contract = Contract::from_json(&contract_json().to_string()).expect("valid");
        assert_eq!(contract.cells_hw(), (15, 20));
        assert_eq!(contract.parameters, Some(841_507));
        assert_eq!(contract.raw["scene_offset"][2], 0.3);
        assert_eq!(contract.encoder, None);
        assert_eq!(contract.mapping_cameras, None);
    }

    #[test]
    fn reads_the_mapping_cameras_and_refuses_non_finite_ones() {
        let mut json = contract_json();
        json["mapping_cameras"] = serde_json::json!({"frame": "world", "units": "m", "up": [0.0, -1.0, 0.0],
            "positions": [[0.1, 0.2, 0.3], [1.0, 2.0, 3.0]]});
        let contract = Contract::from_json(&json.to_string()).expect("valid");
        let cameras = contract.mapping_cameras.expect("listed");
        assert_eq!((cameras.positions[1], cameras.up), ([1.0, 2.0, 3.0], Some([0.0, -1.0, 0.0])));
        let mut in_mm = json.clone();
        in_mm["mapping_cameras"]["units"] = "mm".into();
        // JSON has no infinity; a number past f64's range is the way a file can ask for one.
        let overflowing = json.to_string().replace("[0.1,0.2,0.3]", "[0.1,1e400,0.3]");
        assert!(overflowing.contains("1e400"));
        for text in [in_mm.to_string(), overflowing] {
            let error = Contract::from_json(&text).expect_err("refused");
            assert_eq!(error.code(), "invalid_contract", "{text}");
        }
    }

    #[test]
    fn names_an_embedded_encoder_and_its_licence() {
        let mut json = contract_json();
        json["architecture"]["encoder"] =
            serde_json::json!({"name": "ALIKE-n", "licence": "BSD-3-Clause", "licence_text": "..."});
        let contract = Contract::from_json(&json.to_string()).expect("valid");
        let notice = EncoderNotice { name: "ALIKE-n".into(), licence: "BSD-3-Clause".into() };
        assert_eq!(contract.encoder, Some(notice));
        json["architecture"]["encoder"] = serde_json::json!({"name": "ALIKE-n"});
        let error = Contract::from_json(&json.to_string()).expect_err("no licence");
        assert_eq!(error.code(), "invalid_contract");
    }

    #[test]
    fn rejects_what_the_server_cannot_serve() {
        let cases: [(&str, serde_json::Value); 6] = [
            ("/format", "ascore-scene-v0".into()),
            ("/mode", "sparse".into()),
            ("/stride", 16.into()),
            ("/input/height", 121.into()),
            ("/output/shape", serde_json::json!([1, 3, 16, 20])),
            ("/scene_offset_applied", "none".into()),
        ];
        for (pointer, value) in cases {
            let mut json = contract_json();
            *json.pointer_mut(pointer).expect("field exists") = value;
            let error = Contract::from_json(&json.to_string()).expect_err(pointer);
            assert_eq!(error.code(), "invalid_contract", "{pointer}");
        }
        let error = Contract::from_json("{\"format\": 1}").expect_err("mistyped");
        assert!(error.to_string().contains("missing or mistyped"), "{error}");
    }

    fn sparse_json() -> serde_json::Value {
        let mut json = contract_json();
        json["mode"] = "sparse".into();
        json["output"]["shape"] = serde_json::json!([512, 3]);
        json["detector"] = serde_json::json!({"kind": "harris", "threshold": 0.01, "nms_radius_px": 3,
            "max_keypoints": 512, "border_px": 4, "output": "keypoint_scores"});
        json["features"] = serde_json::json!({"name": "features", "shape": [1, 128, 15, 20],
            "normalisation": "l2_per_cell"});
        json["head"] = serde_json::json!({"input": "descriptors", "shape": [512, 128]});
        json
    }

    #[test]
    fn reads_a_sparse_contract_and_checks_its_shapes() {
        let contract = Contract::from_json(&sparse_json().to_string()).expect("valid");
        let sparse = contract.sparse.as_ref().expect("sparse");
        assert_eq!((sparse.detector.max_keypoints, sparse.descriptor_dim()), (512, 128));
        let cases: [(&str, serde_json::Value); 5] = [
            ("/features/shape", serde_json::json!([1, 128, 16, 20])),
            ("/features/shape", serde_json::json!([1, 1_000_000, 15, 20])),
            ("/head/shape", serde_json::json!([256, 128])),
            ("/output/shape", serde_json::json!([1, 3, 15, 20])),
            ("/detector/kind", "superpoint".into()),
        ];
        for (pointer, value) in cases {
            let mut json = sparse_json();
            *json.pointer_mut(pointer).expect("field exists") = value;
            let error = Contract::from_json(&json.to_string()).expect_err(pointer);
            assert_eq!(error.code(), "invalid_contract", "{pointer}");
        }
        let mut json = sparse_json();
        json.as_object_mut().expect("object").remove("head");
        let error = Contract::from_json(&json.to_string()).expect_err("no head");
        assert!(error.to_string().contains("needs detector, features and head"), "{error}");
    }
}
