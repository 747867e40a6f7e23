"""When the screen-space lookup cannot see the refracted point, and the hybrid R-buffer that falls back to UV.

The screen texture holds only what the camera sees. A refracted point P is *unusable*
for the screen lookup when

- it is **off-screen**: behind the camera (clip w <= MIN_CLIP_W) or |NDC| > 1; or
- it is **occluded**: another opaque surface is in front of it at its projected pixel.
  We read the opaque G-buffer position at the pixel nearest Proj(P), turn both into
  camera-space depth with the frame's V, and call P occluded when its depth exceeds that
  surface's by more than ``tolerance`` (relative): ``depth(P) > (1 + tolerance) * depth(surface)``.
  The nearest pixel, not the 2x2 pixels the bilinear lookup blends and not their farthest:
  the lookup reads the k-times-finer screen texture, whose texels inside a pixel show that
  pixel's surface; a test on the farthest of the 2x2 surfaces missed every occluded point
  within half a pixel of an occluder's edge (a quarter of them on the test's card). The
  relative tolerance absorbs the depth change of an oblique surface inside half a pixel
  and B's depth error (``DEFAULT_TOLERANCE`` says how it was chosen);
- it **lands on the background**: the pixel nearest Proj(P) has no opaque surface
  (coverage 0), so the screen texture holds nothing of P there.

The hybrid R-buffer uses the screen lookup where P is usable and the object texture at
the predicted UV/object index (as the ``uv`` method) where it is not.

With the true target the fallback removes most of the screen lookup's error where targets
are off-screen or occluded; bench/results/design_choices.md has the measurements.
"""

from __future__ import annotations

import torch

from ...formats.frames import OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
from .projection import lookup, project_to_ndc, uv_lookup

# Relative depth tolerance of the occlusion test: the smallest without false alarms on the bunny and the
# occluded case that still catches every occluded target (bench/results/design_choices.md has the sweep).
DEFAULT_TOLERANCE = 0.02

_OPAQUE_POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
_OPAQUE_COVERAGE = layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")


def camera_depth(points_world: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) world points -> (B,1,H,W) distance along the view axis (the camera looks down -Z)."""
    row = view[:, 2].to(points_world.dtype)  # (B,4): the view-space z of a point
    z = torch.einsum("bj,bjhw->bhw", row[:, :3], points_world) + row[:, 3, None, None]
    return -z[:, None]


def _gather(values: torch.Tensor, rows: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
    """values (B,C,H,W) at integer pixel (rows, columns) each (B,1,h,w) -> (B,C,h,w)."""
    batch, channels, height, width = values.shape
    flat = (rows * width + columns).reshape(batch, 1, -1).expand(-1, channels, -1)
    return torch.gather(values.reshape(batch, channels, -1), 2, flat).reshape(batch, channels, *rows.shape[-2:])


def screen_visibility(points_world: torch.Tensor, batch: dict, bounds: SceneBounds,
                      tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """Why the screen lookup of each point fails, as (B,1,H,W) bool masks.

    points_world (B,3,H,W) in scene units; batch holds ``opaque`` (B,C,H,W, positions
    normalised by ``bounds``, as B's input), V and P. Returns ``offscreen``,
    ``occluded``, ``background`` (see the module docstring; occluded and background are
    False where offscreen) and their union ``unusable``.
    """
    ndc, in_frustum = project_to_ndc(points_world, batch["V"], batch["P"])
    opaque = batch["opaque"]
    height, width = opaque.shape[-2:]
    coverage = opaque[:, _OPAQUE_COVERAGE].to(points_world.dtype) > 0.5
    surface = bounds.denormalise(opaque[:, _OPAQUE_POSITION].to(points_world.dtype))
    surface_depth = camera_depth(surface, batch["V"])
    # background pixels hide nothing: infinitely far
    surface_depth = torch.where(coverage, surface_depth, torch.full_like(surface_depth, float("inf")))
    # the nearest pixel (row 0 is the top, NDC y = +1); off-screen points are clamped, then ignored
    columns = ((ndc[:, :1] + 1.0) * 0.5 * width).floor().long().clamp(0, width - 1)
    rows = ((1.0 - ndc[:, 1:2]) * 0.5 * height).floor().long().clamp(0, height - 1)
    point_depth = camera_depth(points_world, batch["V"])
    occluded = in_frustum & (point_depth > (1.0 + tolerance) * _gather(surface_depth, rows, columns))
    background = in_frustum & ~_gather(coverage, rows, columns)
    offscreen = ~in_frustum
    return {"offscreen": offscreen, "occluded": occluded, "background": background,
            "unusable": offscreen | occluded | background, "ndc": ndc}


def hybrid_rbuffer(points_world: torch.Tensor, uv: torch.Tensor, object_index: torch.Tensor, batch: dict,
                   bounds: SceneBounds, object_textures: list, tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """Screen lookup at Proj(points) where usable, object texture at (uv, object_index) elsewhere.

    Returns ``texture`` (B,3,H,W), ``fallback`` (B,1,H,W) bool (the UV lookup was used),
    ``visibility`` (screen_visibility's masks) and ``ndc``.
    """
    visibility = screen_visibility(points_world, batch, bounds, tolerance)
    screen = lookup(batch["screen"], visibility["ndc"])
    fallback = visibility["unusable"]
    texture = torch.where(fallback, uv_lookup(object_textures, uv, object_index).to(screen.dtype), screen)
    return {"texture": texture, "fallback": fallback, "visibility": visibility, "ndc": visibility["ndc"]}
