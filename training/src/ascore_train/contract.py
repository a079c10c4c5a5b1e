"""The model contract's names and how to read and write it in an ONNX file, without importing torch.

`export` writes the contract, `evaluate` (and anything else that only serves a model) reads it; both go through
this module so the key and the tensor names exist once. The fields are documented in `export`.
"""

from __future__ import annotations

import json
from pathlib import Path

import onnx

from .errors import ExportError

CONTRACT_KEY = "ascore.contract"
CONTRACT_FORMAT = "ascore-scene-v1"
INPUT_NAME = "image"
OUTPUT_NAME = "scene_coordinates"


def read_contract(path: str | Path) -> dict:
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as error:  # protobuf raises its own DecodeError for a file that is not ONNX
        raise ExportError(f"{path}: cannot read ONNX model ({error})") from None
    for prop in model.metadata_props:
        if prop.key == CONTRACT_KEY:
            try:
                return json.loads(prop.value)
            except ValueError as error:
                raise ExportError(f"{path}: {CONTRACT_KEY} is not JSON ({error})") from None
    raise ExportError(f"{path}: no {CONTRACT_KEY} metadata; not an ascore scene model")


def set_contract(model: onnx.ModelProto, contract: dict) -> None:
    """Put `contract` into the model's metadata_props, replacing an earlier one."""
    kept = [(p.key, p.value) for p in model.metadata_props if p.key != CONTRACT_KEY]
    del model.metadata_props[:]
    for key, value in kept:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    entry = model.metadata_props.add()
    entry.key, entry.value = CONTRACT_KEY, json.dumps(contract, sort_keys=True)


def write_contract(path: str | Path, contract: dict) -> None:
    """Replace the contract of an exported file (for instance to add the accuracy measured by `evaluate`)."""
    model = onnx.load(str(path))
    set_contract(model, contract)
    onnx.save(model, str(path))


def onnx_session(path: str | Path, threads: int | None = None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
