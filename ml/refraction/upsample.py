"""B at a lower internal resolution: point-sampled inputs, and a joint bilateral upsampling of its output.

Output resolution and network cost are decoupled (the paper renders at 256x256 and
super-resolves 4x): B (and the analytic prior) run on every ``factor``-th pixel of the
G-buffers, and their world position (or NDC) returns to full resolution by joint bilateral
upsampling (Kopf et al., *Joint bilateral upsampling*, SIGGRAPH 2007) guided by the
full-resolution glass front positions and normals: each full-resolution pixel takes the
low-resolution values of its 3x3 neighbours, weighted by a bilinear tent in low-resolution
pixels times exp(-|guide - guide_low|^2 / (2 sigma^2)), so a value never leaks across a glass
silhouette or a crease. The W2S projection and the lookup then run at full resolution. R's
factored head does the same with its shading (ml/models/renderer.renderer_display_at, guided by
``frame_guide``), while the textures it multiplies stay at full resolution.

G-buffers are point-sampled, not averaged: a mean of positions across an edge is a point on no
surface.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...formats.frames import GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT, layout_slice

IMAGE_KEYS = ("opaque", "glass", "glass_mask", "screen", "target_position", "target_valid", "target_uv",
              "target_object_index", "target_albedo", "prior", "direct", "beauty")
# the range weight's width in normalised scene units (positions) and normal differences; a 64-px
# pixel of the bunny is ~0.03 of the box
GUIDE_SIGMA = 0.05
_FRONT_POSITION = layout_slice(GLASS_INPUT_LAYOUT, "front.position")
_FRONT_NORMAL = layout_slice(GLASS_INPUT_LAYOUT, "front.normal")
_COVERAGE = layout_slice(GLASS_INPUT_LAYOUT, "coverage")
_OPAQUE_POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
_OPAQUE_NORMAL = layout_slice(OPAQUE_INPUT_LAYOUT, "normal")
_OPAQUE_COVERAGE = layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")


def point_sampled(batch: dict, factor: int) -> dict:
    """The batch's per-pixel buffers at 1/``factor`` resolution: the pixel nearest each low-resolution pixel's centre.

    The screen texture keeps its own resolution (the lookup reads it by NDC); the camera is unchanged.
    """
    if factor == 1:
        return batch
    out = dict(batch)
    start = factor // 2
    for key in IMAGE_KEYS:
        value = batch.get(key)
        if value is None or key == "screen":
            continue
        out[key] = value[..., start::factor, start::factor]
    return out


def glass_guide(glass: torch.Tensor) -> torch.Tensor:
    """(N, 7, H, W): the coverage-weighted sums over layers of the glass front position and normal, and the
    layer count (scaled so a silhouette weighs like a large jump in position). Continuous inside an
    object, a jump at every silhouette and crease, whatever the layer order."""
    coverage = glass[:, :, _COVERAGE]
    return torch.cat([(glass[:, :, _FRONT_POSITION] * coverage).sum(1), (glass[:, :, _FRONT_NORMAL] * coverage).sum(1),
                      coverage.sum(1) * 4 * GUIDE_SIGMA], dim=1)


def frame_guide(opaque: torch.Tensor, glass: torch.Tensor) -> torch.Tensor:
    """(N, 14, H, W): the opaque surface's position, normal and coverage beside ``glass_guide``: R's shading
    changes at opaque silhouettes and creases as well as at the glass's."""
    coverage = opaque[:, _OPAQUE_COVERAGE]
    return torch.cat([opaque[:, _OPAQUE_POSITION] * coverage, opaque[:, _OPAQUE_NORMAL] * coverage,
                      coverage * 4 * GUIDE_SIGMA, glass_guide(glass)], dim=1)


def guided_upsample(low: torch.Tensor, guide: torch.Tensor, factor: int, sigma: float = GUIDE_SIGMA) -> torch.Tensor:
    """Joint bilateral upsampling of ``low`` (N,C,h,w) to (N,C,h*factor,w*factor), guided by ``guide``
    (N,G,H,W) at full resolution and its point samples at low resolution (see the module docstring).
    Where every neighbour's range weight vanishes, the nearest low-resolution value stands."""
    if factor == 1:
        return low
    h, w = low.shape[-2:]
    start = factor // 2
    guide_low = guide[..., start::factor, start::factor]
    # low-resolution pixel j holds full-resolution pixel j * factor + start; full-resolution pixel i
    # lies in cell i // factor, at this offset from the cell's sample, in low-resolution pixels
    offset_rows = _offsets(h, factor, low)
    offset_cols = _offsets(w, factor, low)
    padded_low = F.pad(low, (1, 1, 1, 1), mode="replicate")
    padded_guide = F.pad(guide_low, (1, 1, 1, 1), mode="replicate")
    numerator, denominator = 0.0, 0.0
    scale = -1.0 / (2 * sigma * sigma)
    for dy in (-1, 0, 1):
        tent_rows = _tent(offset_rows, dy, h, factor)
        for dx in (-1, 0, 1):
            tent_cols = _tent(offset_cols, dx, w, factor)
            if not bool((tent_rows > 0).any()) or not bool((tent_cols > 0).any()):
                continue  # e.g. factor 2 never reaches the next cell
            window = (..., slice(1 + dy, 1 + dy + h), slice(1 + dx, 1 + dx + w))
            values = F.interpolate(padded_low[window], scale_factor=factor, mode="nearest")
            neighbour_guide = F.interpolate(padded_guide[window], scale_factor=factor, mode="nearest")
            difference = ((guide - neighbour_guide) ** 2).sum(1, keepdim=True)
            weight = (tent_rows[:, None] * tent_cols[None, :]) * torch.exp(difference * scale)
            numerator = numerator + weight * values
            denominator = denominator + weight
    nearest = F.interpolate(low, scale_factor=factor, mode="nearest")
    return torch.where(denominator > 1e-8, numerator / denominator.clamp(min=1e-8), nearest)


def _offsets(size: int, factor: int, like: torch.Tensor) -> torch.Tensor:
    index = torch.arange(size * factor, device=like.device)
    return ((index - factor // 2) / factor - index // factor).to(like.dtype)


def _tent(offsets: torch.Tensor, shift: int, size: int, factor: int) -> torch.Tensor:
    """Bilinear weight of the neighbour ``shift`` cells away (0 where that neighbour is outside the image)."""
    weight = (1.0 - (offsets - shift).abs()).clamp(min=0.0)
    cell = torch.arange(size * factor, device=offsets.device) // factor + shift
    return torch.where((cell >= 0) & (cell < size), weight, torch.zeros_like(weight))
