//! The model contract: JSON under the ONNX metadata key `ascore.contract`, written by the trainer's `export`
//! (training/src/ascore_train/export.py documents every field) and checked here before a model is served.
//!
//! The server relies on these fields; anything else in the JSON (architecture, training summary, accuracy) is
//! kept verbatim and shown by `GET /v1/scenes/{scene}`.

use serde::{Deserialize, Serialize};

use crate::Error;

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

/// The fields of the contract the server uses, validated; `raw` keeps the whole JSON.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// `dense` (sparse scenes are not served yet).
    pub mode: String,
    /// Network input.
    pub input: InputSpec,
    /// Output stride in pixels (8).
    pub stride: usize,
    /// Network output.
    pub output: OutputSpec,
    /// Parameter count from `architecture.parameters`, when present.
    pub parameters: Option<u64>,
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
        if c.mode != "dense" {
            return invalid(format!("mode {:?} is not served (dense only)", c.mode));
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
        let expected_shape = [1, 3, h / STRIDE, w / STRIDE];
        if c.output.shape != expected_shape {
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
        Ok(Self { mode: c.mode, input: c.input, stride: c.stride, output: c.output, parameters, raw })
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
}
