"""The lookup scene as one graph: image -> frozen encoder -> cell descriptors -> the mapping frames whose global
descriptors are nearest (TopK over frames) -> in each of those frames the most similar cell -> scene
coordinates per cell.

The output is the dense contract's `[1, 3, H/8, W/8]` in world metres, so a server runs it as any dense scene.
Map descriptors are stored as int8 (round(127 d) of the L2-normalised d; cosine order is kept to within the
rounding) and the coordinates as float32. A query cell's coordinate is the softmax-weighted mean (cosine
similarity / `temperature`) of its best cell in each retrieved frame: mostly the same surface point seen from
nearby mapping frames at slightly different cell offsets, so the mean lands between cell centres (RedKitchen:
median 2.33 -> 2.16 cm, 41 -> 42-44 % within 2 cm / 2 deg; training/README.md, "Lookup scenes"). The best cell
per frame is an ArgMax over one axis: a TopK over all retrieved cells costs tract 0.7 s per query.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .build import LookupMap, global_descriptor, project
from .encoder import AlikeCells

INT8_SCALE = 127.0


def quantise_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """int8 codes of L2-normalised descriptors (components in [-1, 1])."""
    return np.clip(np.rint(descriptors * INT8_SCALE), -127, 127).astype(np.int8)


class LookupGraph(nn.Module):
    """image_b1hw ([1, 1, H, W], x/255*2-1) -> coords_b3hw ([1, 3, H/8, W/8], world metres)."""

    def __init__(self, encoder: AlikeCells, lookup_map: LookupMap, retrieve_frames: int, temperature: float):
        super().__init__()
        self.encoder = encoder
        self.retrieve_frames = min(retrieve_frames, lookup_map.frames)
        self.temperature = temperature
        self.cells = lookup_map.cells
        self.grid_hw = (encoder.height // 8, encoder.width // 8)
        self.grid_px = (encoder.height, encoder.width)
        self.register_buffer("projection_ed", torch.from_numpy(lookup_map.projection_ed))
        self.register_buffer("map_codes_fcd", torch.from_numpy(quantise_descriptors(lookup_map.descriptors_fcd)))
        self.register_buffer("map_coords_fc3", torch.from_numpy(lookup_map.coords_fc3))
        self.register_buffer("map_global_fd", torch.from_numpy(lookup_map.global_fd))
        self.eval()

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        encoded_ce = self.encoder(image_b1hw)[0].flatten(1).transpose(0, 1)
        query_cd = project(encoded_ce, self.projection_ed)
        frame_scores_f = torch.matmul(self.map_global_fd, global_descriptor(query_cd))
        frames_k = torch.topk(frame_scores_f, self.retrieve_frames).indices
        codes_kcd = self.map_codes_fcd[frames_k].to(torch.float32)
        # The int8 codes' scale goes on the smaller operand, so that similarities are cosines in [-1, 1] and the
        # temperature has its nominal meaning.
        query_scaled_cd = query_cd * (1.0 / INT8_SCALE)
        coords_n3 = self.map_coords_fc3[frames_k].reshape(-1, 3)
        # One [query cells, map cells] similarity block per retrieved frame, reduced at once while it is still in
        # cache (one [query cells, k * map cells] product cost tract twice as much: memory-bound, not arithmetic).
        best, index = [], []
        for k in range(self.retrieve_frames):
            similarity_cc = torch.matmul(query_scaled_cd, codes_kcd[k].transpose(0, 1))
            index_c1 = torch.argmax(similarity_cc, dim=1, keepdim=True)
            best.append(torch.gather(similarity_cc, 1, index_c1))
            index.append(index_c1 + k * self.cells)
        best_ck, index_ck = torch.cat(best, dim=1), torch.cat(index, dim=1)
        coords_ck3 = coords_n3[index_ck]
        weights_ck = torch.softmax(best_ck * (1.0 / self.temperature), dim=1)
        coords_c3 = (weights_ck.unsqueeze(2) * coords_ck3).sum(dim=1)
        height, width = self.grid_hw
        return coords_c3.transpose(0, 1).reshape(1, 3, height, width)
