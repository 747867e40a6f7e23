"""Per-pixel strata of the known failure cases, from the ground truth of a batch (pure torch).

A stratum is a (B,1,H,W) bool mask of glass pixels where a screen-space method is bound
to fail, so metrics can be reported on those pixels alone:

- ``offscreen_mask``: the ray-traced target lies outside the view (|NDC| > 1 or behind the
  camera): the screen texture simply does not hold it.
- ``occluded_mask``: the target projects inside the view, but the camera sees another,
  nearer opaque surface at that pixel: the screen texture holds the occluder, not the
  target.
- ``invalid_mask``: glass pixels without a target (total internal reflection, an escaped
  ray, the bounce limit); nothing is supervised there, so a method's output there is
  only checked for being finite.

The first two are subsets of ``losses.supervised_mask`` (glass & valid target) and are
disjoint. Batches are those of ``dataset.RefractionFrames``; the occlusion test needs the
box the batch's opaque positions were normalised with (``frames.bounds``).
"""

from __future__ import annotations

import torch

from ...formats.frames import OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
from ..data.refraction_frames import supervised_mask
from .projection import project_to_ndc

# The target counts as hidden when it is this much (relative) farther than the opaque
# surface at the pixel nearest its projection. The nearest pixel because the lookup reads
# the k-times-finer screen texture, whose texels inside a pixel show that pixel's surface;
# the tolerance absorbs the depth change of an oblique surface within half a pixel. Same
# definition and value as ml/refraction/fallback.py's test, so "occluded" means one thing in the
# strata and in the hybrid method's fallback.
OCCLUSION_RELATIVE_TOLERANCE = 0.02


def camera_depth(points_world: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) world points -> (B,1,H,W) distance in front of the camera along its axis (-z_view)."""
    rotation = view[:, 2, :3].to(points_world.dtype)
    offset = view[:, 2, 3].to(points_world.dtype)
    return -(torch.einsum("bj,bjhw->bhw", rotation, points_world) + offset[:, None, None])[:, None]


def offscreen_mask(batch: dict) -> torch.Tensor:
    """Supervised glass pixels whose target lies off-screen or behind the camera."""
    _, in_frustum = project_to_ndc(batch["target_position"], batch["V"], batch["P"])
    return supervised_mask(batch) & ~in_frustum


def invalid_mask(batch: dict) -> torch.Tensor:
    """Glass pixels without a refraction target (TIR, escaped, bounce limit)."""
    return (batch["glass_mask"] > 0.5) & (batch["target_valid"] <= 0.5)


def _gather_pixels(image: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """image (B,C,H,W) at integer pixel (rows, cols) of shape (B,H,W) -> (B,C,H,W)."""
    batch, channels, height, width = image.shape
    flat = (rows * width + cols).reshape(batch, 1, -1).expand(-1, channels, -1)
    return torch.gather(image.reshape(batch, channels, -1), 2, flat).reshape(batch, channels, height, width)


def occluded_mask(batch: dict, bounds: SceneBounds,
                  relative_tolerance: float = OCCLUSION_RELATIVE_TOLERANCE) -> torch.Tensor:
    """Supervised, on-screen glass pixels whose target is hidden in the camera view by a nearer opaque surface.

    The opaque G-buffer (glass removed) at the pixel nearest the target's projection is
    what the screen texture shows there; the target is hidden when its camera depth
    exceeds that surface's by more than ``relative_tolerance``. A pixel without an opaque
    surface (background) hides nothing.
    """
    target = batch["target_position"]
    ndc, in_frustum = project_to_ndc(target, batch["V"], batch["P"])
    height, width = target.shape[-2:]
    cols = ((ndc[:, 0] + 1.0) * 0.5 * width).floor().long().clamp(0, width - 1)
    rows = ((1.0 - ndc[:, 1]) * 0.5 * height).floor().long().clamp(0, height - 1)
    opaque = batch["opaque"]
    coverage = opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")]
    positions = bounds.denormalise(opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, "position")])
    surface_depth = torch.where(coverage > 0.5, camera_depth(positions, batch["V"]),
                                torch.full_like(coverage, float("inf")))
    hidden = camera_depth(target, batch["V"]) > _gather_pixels(surface_depth, rows, cols) * (1.0 + relative_tolerance)
    return supervised_mask(batch) & in_frustum & hidden


def strata_masks(batch: dict, bounds: SceneBounds) -> dict[str, torch.Tensor]:
    """Every stratum of one batch by name (plus ``supervised``, the pixels all metrics use)."""
    return {"supervised": supervised_mask(batch), "offscreen": offscreen_mask(batch),
            "occluded": occluded_mask(batch, bounds), "invalid": invalid_mask(batch)}
