"""Lookup scenes (issue 22): a frozen pretrained encoder and a map of mapping-frame cells with their scene
coordinates, exported as one dense-contract ONNX graph; no per-scene training.

- `encoder`: ALIKE read from its state dict, descriptors at the cell centres;
- `build`: the map (descriptors, coordinates, per-frame global descriptors) from frames with depth;
- `graph`: the query graph (retrieval TopK, nearest map cells, similarity-weighted coordinates);
- `export`: `ascore-train map --method lookup`, its contract and checks.
"""
