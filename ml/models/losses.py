"""Losses of B: masked L1 on the target plus total variation (paper Eq. 7); uv adds cross-entropy.

ssnrb's data term has two parts, both on B's world-position prediction: ``world_l1``, L1
to the target position in coordinates normalised by the scene box, and ``ndc_l1``, L1
between Proj_ndc(prediction) and Proj_ndc(target), the error the screen-space lookup
actually sees. The NDC term carries the gradient where the lookup is sensitive; the world
term, weighted 0.1, pins the depth along the line of sight (which NDC cannot see).
``hybrid`` adds uv's terms and needs that depth for its occlusion test, so its world term
weighs ``HYBRID_WORLD_WEIGHT`` = 0.5. The measurements that chose the weights are in
bench/results/design_choices.md.

The supervised mask is glass & valid (a refracted path that reached an opaque surface);
the TV term acts on the predicted coordinates inside the glass mask. Both are means over
the pixels (or neighbour pairs) they cover and over channels, so weights do not depend
on the resolution.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
import torch.nn.functional as F

from ...formats.frames import SceneBounds
from ..data.refraction_frames import supervised_mask
from ..refraction.projection import clip_coordinates, MIN_CLIP_W, NDC_LIMIT

# CrystalNet weighs its UV L1 5x against the index cross-entropy.
UV_L1_WEIGHT = 5.0


# Under torchrun the loop sets this to a sum over ranks, so that every masked mean below
# divides by the global batch's count: each rank's loss is then its share of the mean one
# process would compute on the whole batch (ml/train/loop.run_loop).
_count_total = None


@contextmanager
def counts_summed_by(total):
    """Inside, masked means divide by ``total(count)`` (e.g. the count summed over ranks) instead of ``count``."""
    global _count_total
    previous, _count_total = _count_total, total
    try:
        yield
    finally:
        _count_total = previous


def _denominator(count: torch.Tensor) -> torch.Tensor:
    count = count if _count_total is None else _count_total(count)
    return count.clamp(min=1.0)


def masked_l1(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |prediction - target| over masked pixels and channels; 0 for an empty mask."""
    mask = mask.to(prediction.dtype)
    total = ((prediction - target).abs() * mask).sum()
    return total / _denominator(mask.sum() * prediction.shape[1])


def masked_total_variation(coordinates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Eq. 7 over neighbour pairs with both pixels in the mask, as a mean per pair and channel."""
    mask = mask.to(coordinates.dtype)
    vertical_pairs = mask[:, :, 1:, :] * mask[:, :, :-1, :]
    horizontal_pairs = mask[:, :, :, 1:] * mask[:, :, :, :-1]
    vertical = ((coordinates[:, :, 1:, :] - coordinates[:, :, :-1, :]).abs() * vertical_pairs).sum()
    horizontal = ((coordinates[:, :, :, 1:] - coordinates[:, :, :, :-1]).abs() * horizontal_pairs).sum()
    pairs = (vertical_pairs.sum() + horizontal_pairs.sum()) * coordinates.shape[1]
    return (vertical + horizontal) / _denominator(pairs)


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
HYBRID_WORLD_WEIGHT = 0.5


def default_world_weight(method: str) -> float:
    """The world term's weight a method trains with unless told otherwise (see the module docstring)."""
    return HYBRID_WORLD_WEIGHT if method == "hybrid" else WORLD_WEIGHT


def _uv_terms(coordinates: torch.Tensor, logits: torch.Tensor, batch: dict, mask: torch.Tensor, parts: dict):
    """CrystalNet's UV data term: index cross-entropy + 5 * UV L1, on the supervised mask."""
    index = batch["target_object_index"][:, 0].round().long().clamp(0, logits.shape[1] - 1)
    cross_entropy = F.cross_entropy(logits, index, reduction="none")[:, None]
    weight = mask.to(cross_entropy.dtype)
    parts["cross_entropy"] = (cross_entropy * weight).sum() / _denominator(weight.sum())
    parts["uv_l1"] = masked_l1(coordinates, batch["target_uv"], mask)
    return parts["cross_entropy"] + UV_L1_WEIGHT * parts["uv_l1"]


def generator_loss(method: str, output: torch.Tensor, batch: dict, bounds: SceneBounds,
                   tv_weight: float, world_weight: float | None = None,
                   ndc_weight: float = NDC_WEIGHT) -> tuple[torch.Tensor, dict[str, float]]:
    """(total loss, its parts as floats) for B's raw head output (B, out, H, W).

    ``world_weight`` None: the method's default (``default_world_weight``).
    """
    world_weight = default_world_weight(method) if world_weight is None else world_weight
    output = output.float()  # losses in float32 also under autocast
    mask = supervised_mask(batch)
    glass = batch["glass_mask"] > 0.5
    parts = {}
    if method in ("ssnrb", "hybrid"):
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
        if method == "hybrid":
            data = data + _uv_terms(output[:, 3:5], output[:, 5:], batch, mask, parts)
    elif method == "screen":
        coordinates = output[:, :2]
        ndc, defined = target_ndc(batch)
        data = masked_l1(coordinates, ndc, mask & defined)
    elif method == "uv":
        coordinates = output[:, :2]
        data = _uv_terms(coordinates, output[:, 2:], batch, mask, parts)
    else:
        raise ValueError(f"unknown method {method!r}")
    # hybrid: the smoothness prior on the world position and on the UV (both are looked up)
    tv_coordinates = output[:, :5] if method == "hybrid" else coordinates
    tv = masked_total_variation(tv_coordinates, glass)
    total = data + tv_weight * tv
    parts.update(data=data, tv=tv)
    return total, {name: float(value.detach()) for name, value in parts.items()}
