"""Losses of B: masked L1 on the target plus total variation (paper Eq. 7); uv adds cross-entropy.

The supervised mask is glass & valid (a refracted path that reached an opaque surface);
the TV term acts on the predicted coordinates inside the glass mask. Both are means over
the pixels (or neighbour pairs) they cover and over channels, so weights do not depend
on the resolution.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .dataset import SceneBounds
from .projection import clip_coordinates, MIN_CLIP_W, NDC_LIMIT

# CrystalNet weighs its UV L1 5x against the index cross-entropy.
UV_L1_WEIGHT = 5.0


def masked_l1(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |prediction - target| over masked pixels and channels; 0 for an empty mask."""
    mask = mask.to(prediction.dtype)
    total = ((prediction - target).abs() * mask).sum()
    return total / (mask.sum() * prediction.shape[1]).clamp(min=1.0)


def masked_total_variation(coordinates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Eq. 7 over neighbour pairs with both pixels in the mask, as a mean per pair and channel."""
    mask = mask.to(coordinates.dtype)
    vertical_pairs = mask[:, :, 1:, :] * mask[:, :, :-1, :]
    horizontal_pairs = mask[:, :, :, 1:] * mask[:, :, :, :-1]
    vertical = ((coordinates[:, :, 1:, :] - coordinates[:, :, :-1, :]).abs() * vertical_pairs).sum()
    horizontal = ((coordinates[:, :, :, 1:] - coordinates[:, :, :, :-1]).abs() * horizontal_pairs).sum()
    pairs = (vertical_pairs.sum() + horizontal_pairs.sum()) * coordinates.shape[1]
    return (vertical + horizontal) / pairs.clamp(min=1.0)


def supervised_mask(batch: dict) -> torch.Tensor:
    return (batch["glass_mask"] > 0.5) & (batch["target_valid"] > 0.5)


def target_ndc(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Proj(target.position), unclamped inside +-NDC_LIMIT, and where it is defined (in front of the camera)."""
    clip = clip_coordinates(batch["target_position"], batch["V"], batch["P"])
    w = clip[:, 3:4]
    ndc = (clip[:, :2] / w.clamp(min=MIN_CLIP_W)).clamp(-NDC_LIMIT, NDC_LIMIT)
    return ndc, w > MIN_CLIP_W


def generator_loss(method: str, output: torch.Tensor, batch: dict, bounds: SceneBounds,
                   tv_weight: float, world_weight: float = 1.0,
                   ndc_weight: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
    """(total loss, its parts as floats) for B's raw head output (B, out, H, W)."""
    output = output.float()  # losses in float32 also under autocast
    mask = supervised_mask(batch)
    glass = batch["glass_mask"] > 0.5
    parts = {}
    if method == "ssnrb":
        coordinates = output[:, :3]
        parts["world_l1"] = masked_l1(coordinates, bounds.normalise(batch["target_position"]), mask)
        data = world_weight * parts["world_l1"]
        if ndc_weight:
            clip = clip_coordinates(bounds.denormalise(coordinates), batch["V"], batch["P"])
            w = clip[:, 3:4]
            predicted_ndc = (clip[:, :2] / w.clamp(min=MIN_CLIP_W)).clamp(-NDC_LIMIT, NDC_LIMIT)
            ndc, defined = target_ndc(batch)
            parts["ndc_l1"] = masked_l1(predicted_ndc, ndc, mask & defined)
            data = data + ndc_weight * parts["ndc_l1"]
    elif method == "screen":
        coordinates = output[:, :2]
        ndc, defined = target_ndc(batch)
        data = masked_l1(coordinates, ndc, mask & defined)
    elif method == "uv":
        coordinates = output[:, :2]
        logits = output[:, 2:]
        index = batch["target_object_index"][:, 0].round().long().clamp(0, logits.shape[1] - 1)
        cross_entropy = F.cross_entropy(logits, index, reduction="none")[:, None]
        weight = mask.to(cross_entropy.dtype)
        parts["cross_entropy"] = (cross_entropy * weight).sum() / weight.sum().clamp(min=1.0)
        parts["uv_l1"] = masked_l1(coordinates, batch["target_uv"], mask)
        data = parts["cross_entropy"] + UV_L1_WEIGHT * parts["uv_l1"]
    else:
        raise ValueError(f"unknown method {method!r}")
    tv = masked_total_variation(coordinates, glass)
    total = data + tv_weight * tv
    parts.update(data=data, tv=tv)
    return total, {name: float(value.detach()) for name, value in parts.items()}
