"""Training on crops around glass: N x N windows of a batch's frames, each centred on a glass pixel.

Only glass pixels carry B's loss, and on the draft scenes they cover a fraction of the
frame, so a crop around them keeps most of the supervision at a fraction of the pixels.
Nothing in B's loss needs the crop's place in the frame: B's inputs carry absolute world
positions and the per-pixel view direction (computed from the full frame's camera before
cropping), and the NDC term projects predicted and target *world* positions with the
frame's own V, P, so no pixel coordinate enters; TV compares neighbours inside the crop.
The screen texture (only used by lookups, never by the loss) and V, P stay whole.

A crop's centre is a pure function of (seed, step, sample), so a resumed run sees the
same crops as an uninterrupted one.
"""

from __future__ import annotations

import numpy as np
import torch

# the arrays with the frame's pixel grid as their last two axes (glass is (B, L, C, H, W))
PIXEL_GRID_ARRAYS = ("opaque", "glass", "glass_mask", "target_position", "target_valid", "target_uv",
                     "target_object_index", "target_albedo", "prior",  # prior: the analytic base's, on full frames
                     "glass_slot")  # a peel batch's (B, K, H, W) slot of each peel


def crop_windows(glass_mask: torch.Tensor, size: int, seed: int, step: int) -> list[tuple[int, int]]:
    """Top-left (row, column) of one size x size window per frame, centred on a random glass pixel.

    glass_mask (B,1,H,W); a window is shifted to lie inside the frame; a frame without
    glass gets a uniformly random window.
    """
    batch, _, height, width = glass_mask.shape
    size_h, size_w = min(size, height), min(size, width)
    windows = []
    for sample in range(batch):
        rng = np.random.default_rng([seed, step, sample, 0xC509])
        rows, columns = np.nonzero(glass_mask[sample, 0].cpu().numpy() > 0.5)
        if len(rows):
            pick = rng.integers(len(rows))
            centre_row, centre_column = int(rows[pick]), int(columns[pick])
        else:
            centre_row, centre_column = int(rng.integers(height)), int(rng.integers(width))
        top = min(max(centre_row - size_h // 2, 0), height - size_h)
        left = min(max(centre_column - size_w // 2, 0), width - size_w)
        windows.append((top, left))
    return windows


def crop_batch(batch: dict, size: int, seed: int, step: int) -> dict:
    """The batch with every pixel-grid array cut to its frame's window (other entries unchanged)."""
    windows = crop_windows(batch["glass_mask"], size, seed, step)
    height, width = batch["glass_mask"].shape[-2:]
    size_h, size_w = min(size, height), min(size, width)
    cropped = dict(batch)
    for name in PIXEL_GRID_ARRAYS:
        if name in batch:
            cropped[name] = torch.stack([batch[name][sample, ..., top:top + size_h, left:left + size_w]
                                         for sample, (top, left) in enumerate(windows)])
    return cropped
