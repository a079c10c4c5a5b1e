"""`ascore-train map --method lookup`: frames with poses and depth -> one dense-contract scene file.

The file is written only when everything checked out: the encoder loads, the map has frames with depth, the file
fits `max_file_mb`, ONNX Runtime reproduces PyTorch's coordinates on a mapping frame. It is written to a
temporary name beside the target and renamed, so a failure leaves nothing behind.

Contract fields beyond the dense ones (export.py documents those): `method: "lookup"`, `architecture.encoder`
(name, file name, sha256, licence name and its full text, which BSD-3-Clause asks to keep with binary copies),
`architecture.lookup` (retrieval and neighbour settings, descriptor coding) and `map` (frames, cells, bytes).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from pathlib import Path

import torch

from ..contract import CONTRACT_FORMAT, INPUT_NAME, OUTPUT_NAME, mapping_cameras
from ..data import Dataset
from ..errors import ExportError
from ..export import check_parity, dense_io_contract, export_graph, image_tensor
from ..heldout import gate_on_held_out
from ..settings import LookupSettings, holdout_split
from ..targets import prepare_frame
from .build import MIN_VALID_CELLS, LookupMap, MapError, build_map
from .encoder import AlikeCells, EncoderError, load_alike
from .graph import LookupGraph

PARITY_TOLERANCE_M = 1e-3


def encoder_record(path: Path) -> dict:
    """Name, file, sha256 and licence of an encoder file; its folder must hold the LICENSE that goes with it."""
    licence = path.parent / "LICENSE"
    if not licence.is_file():
        raise EncoderError(
            f"{path}: no LICENSE beside the encoder; a scene file that embeds it must carry its licence text"
        )
    text = licence.read_text(encoding="utf-8", errors="replace")
    name = "BSD-3-Clause" if "Redistribution and use in source and binary forms" in text else "see licence_text"
    return {
        "name": f"ALIKE-{path.stem.split('-')[-1]}" if path.stem.startswith("alike-") else path.stem,
        "family": "ALIKE (Zhao et al., IEEE TMM 2022), frozen",
        "file": path.name,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "licence": name,
        "licence_text": text,
    }


def map_bytes(frames: int, cells: int, dims: int, encoder_dim: int) -> int:
    """Bytes a map adds to the file: int8 descriptors and float32 coordinates per entry, a float32 global
    descriptor per frame, the float32 projection."""
    return frames * (cells * (dims + 3 * 4) + dims * 4) + encoder_dim * dims * 4


def build_lookup_contract(
    graph: LookupGraph, settings: LookupSettings, encoder: dict, lookup_map: LookupMap, training: dict
) -> dict:
    valid = lookup_map.valid_fc
    centre = lookup_map.coords_fc3[valid].mean(axis=0)
    contract = {
        "format": CONTRACT_FORMAT,
        "mode": "dense",
        "method": "lookup",
        **dense_io_contract(settings.height, settings.width),
        # Map coordinates are stored in the world frame, so there is no offset to add; the centre of the map
        # is recorded for information, as the regression scenes record theirs.
        "scene_offset": [float(x) for x in centre],
        "scene_offset_applied": "in_graph",
        "architecture": {
            "name": "A-SCoRe lookup (frozen encoder, nearest map cells)",
            "encoder": encoder,
            "lookup": {
                "retrieve_frames": graph.retrieve_frames,
                "temperature": graph.temperature,
                "descriptor": "PCA projection of the encoder's descriptor, L2-normalised",
                "global_descriptor": "L2-normalised mean of the frame's cell descriptors",
                "descriptor_coding": "int8, round(127 d)",
                "coordinate": "softmax(similarity / temperature)-weighted mean of each retrieved frame's best cell",
            },
            "parameters": int(sum(p.numel() for p in graph.encoder.parameters())),
        },
        "map": {
            "frames": lookup_map.frames,
            "cells_per_frame": lookup_map.cells,
            "valid_cells": int(valid.sum()),
            "descriptor_dim": int(lookup_map.descriptors_fcd.shape[2]),
            "bytes": map_bytes(lookup_map.frames, lookup_map.cells, *lookup_map.projection_ed.shape[::-1]),
            "frames_skipped": lookup_map.skipped,
        },
        "training": training,
        "accuracy": None,
    }
    return json.loads(json.dumps(contract))


def map_lookup_scene(
    dataset: Dataset, encoder_path: str | Path, out: str | Path, settings: LookupSettings, progress=None
) -> tuple[dict, dict | None]:
    """Builds and writes the lookup scene from the mapping frames of `settings.holdout`; returns its contract and
    the held-out evaluate report (None with holdout "none"). Raises EncoderError, MapError, ExportError or (held-out
    accuracy under the minimum) AscoreError before anything is written."""
    started = time.perf_counter()
    encoder_path, out = Path(encoder_path), Path(out)
    if settings.height % 8 or settings.width % 8 or settings.height <= 0 or settings.width <= 0:
        raise ExportError(f"input size {settings.width}x{settings.height} must be positive multiples of 8")
    if settings.retrieve_frames < 1 or settings.descriptor_dim < 1 or not settings.temperature > 0:
        raise ExportError("retrieve_frames and descriptor_dim must be >= 1 and temperature > 0")
    encoder = AlikeCells(load_alike(encoder_path), settings.height, settings.width)
    record = encoder_record(encoder_path)
    all_frames = dataset
    dataset, held = holdout_split(dataset, settings.holdout, settings.holdout_gap)
    # The size limit can be checked before any frame is encoded: every frame holds the same number of cells.
    cells = (settings.height // 8) * (settings.width // 8)
    if settings.cells_per_frame < MIN_VALID_CELLS:
        raise ExportError(f"cells_per_frame {settings.cells_per_frame} must be at least {MIN_VALID_CELLS}")
    cells = min(cells, settings.cells_per_frame)
    dims = min(settings.descriptor_dim, encoder.dim)
    upper_bytes = map_bytes(len(dataset.frames), cells, dims, encoder.dim)
    limit_bytes = settings.max_file_mb * 1e6
    if upper_bytes > limit_bytes:
        most = int((limit_bytes - map_bytes(0, cells, dims, encoder.dim)) // map_bytes(1, cells, dims, 0))
        raise MapError(
            f"a map of {len(dataset.frames)} frames at {settings.width}x{settings.height} takes "
            f"{upper_bytes / 1e6:.1f} MB, over the limit of {settings.max_file_mb:g} MB; use at most {most} frames "
            "(for instance every second one) or raise --max-file-mb"
        )
    lookup_map = build_map(encoder, dataset, dims, settings.cells_per_frame, progress)
    graph = LookupGraph(encoder, lookup_map, settings.retrieve_frames, settings.temperature)
    mapping_s = time.perf_counter() - started
    training = {
        "dataset": all_frames.summary(),
        "frames": lookup_map.frames,
        "holdout": {"spec": settings.holdout, "gap": settings.holdout_gap, "frames": len(held.frames) if held else 0},
        "resolution": [settings.height, settings.width],
        "valid_cell_fraction": float(lookup_map.valid_fc.mean()),
        "mapping_seconds": round(mapping_s, 1),
        "hardware": {"device": "cpu", "platform": platform.platform(), "torch": torch.__version__},
    }
    contract = build_lookup_contract(graph, settings, record, lookup_map, training)
    mapped = set(lookup_map.frame_names)
    contract["mapping_cameras"] = mapping_cameras([f.world_from_camera for f in dataset.frames if f.name in mapped])
    sample = prepare_frame(next(f for f in dataset.frames if f.name == lookup_map.frame_names[0]), *graph.grid_px)
    image_b1hw = image_tensor(sample.image_hw)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial-{os.getpid()}")
    report = None
    try:
        export_graph(graph, graph, (image_b1hw,), [INPUT_NAME], [OUTPUT_NAME], partial, contract)
        check_parity(graph, partial, image_b1hw, tolerance=PARITY_TOLERANCE_M)
        size = partial.stat().st_size
        if size > limit_bytes:
            raise MapError(f"the scene file is {size / 1e6:.1f} MB, over the limit of {settings.max_file_mb:g} MB")
        if held is not None:
            report = gate_on_held_out(partial, held, contract, training["holdout"], settings.min_pct_10cm_5deg, out)
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
    return contract, report
