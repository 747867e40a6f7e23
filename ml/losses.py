"""Losses of B: masked L1 on the target plus total variation (paper Eq. 7); uv adds cross-entropy.

ssnrb's data term has two parts, both on B's world-position prediction:
- ``world_l1``: L1 to the target position, in coordinates normalised by the scene box;
- ``ndc_l1``: L1 between Proj_ndc(prediction) and Proj_ndc(target) (Eq. 6 through the
  frame's own V, P, differentiable), i.e. the error the screen-space lookup actually sees.
World L1 alone weighs every direction alike, but an error along the line of sight costs
the lookup nothing while one across it shifts the lookup by (f / depth) NDC per scene
unit; and how a normalised-box unit compares to an NDC unit depends on the box and the
camera distance. The NDC term carries the gradient where the lookup is sensitive; the
world term, weighted 0.1, stays to pin the depth along the line of sight (which NDC
cannot see) and keeps the prediction a world position.

Measured (size s, 1500 steps, batch 4, lr 2e-3, opaque-position base, mean of seeds 0
and 1; L1 of the R-buffer against the ray-traced albedo, held-out frames):

    data term                   test scene 32x32 (val / test)   bunny 64x64 (val / test)
    world L1 only (seed 0)          0.071 / 0.078                     -
    world + NDC, weights 1, 1       0.073 / 0.076                 0.207 / 0.231
    world + NDC, weights 0.1, 1     0.064 / 0.060                 0.196 / 0.222
    (screen, direct NDC)            0.069 / 0.070                 0.203 / 0.228

The price of the small world weight is depth along the line of sight: the mean world
coordinate error grows (0.21 -> 0.51 scene units on the test scene) while the NDC error
falls; a use of B's positions that needs their depth (an occlusion test against the
depth buffer) should raise ``world_weight``.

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


# ssnrb's data term: world L1 (normalised units) + NDC L1 (see the module docstring)
WORLD_WEIGHT = 0.1
NDC_WEIGHT = 1.0
NDC_MIN_DEPTH_RATIO = 0.5


def generator_loss(method: str, output: torch.Tensor, batch: dict, bounds: SceneBounds,
                   tv_weight: float, world_weight: float = WORLD_WEIGHT,
                   ndc_weight: float = NDC_WEIGHT) -> tuple[torch.Tensor, dict[str, float]]:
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
            target_w = clip_coordinates(batch["target_position"], batch["V"], batch["P"])[:, 3:4]
            # Only where the prediction lies in front of the camera, at least half the target's
            # depth away: near w = 0 the projection's gradient grows as 1/w (and behind the
            # camera it points the wrong way), so such pixels are left to world_l1 to pull back.
            sane = w.detach() > NDC_MIN_DEPTH_RATIO * target_w
            parts["ndc_l1"] = masked_l1(predicted_ndc, ndc, mask & defined & sane)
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
