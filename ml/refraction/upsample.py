"""B and R at a lower internal resolution, on torch batches: point-sampled inputs, and the joint bilateral upsampling
of image_space/upsample.py, the one implementation (numpy, because the Blender preview runs it without torch).

Output resolution and network cost are decoupled (the paper renders at 256x256 and super-resolves 4x): the network
runs on every ``factor``-th pixel of the G-buffers and its output returns to full resolution guided by full-resolution
G-buffers (that module's docstring says how). R's factored head upsamples its shading so
(ml/models/renderer.renderer_display_at, guided by ``frame_guide``), while the textures it multiplies stay at full
resolution. Not differentiable: run at inference, never inside a loss.
"""

from __future__ import annotations

import torch

from ...image_space import upsample as numpy_upsample
from ...image_space.upsample import GUIDE_SIGMA  # noqa: F401  (re-exported for this module's importers)

IMAGE_KEYS = ("opaque", "glass", "glass_mask", "screen", "target_position", "target_valid", "target_uv",
              "target_object_index", "target_albedo", "prior", "direct", "beauty", "glass_slot")


def point_sampled(batch: dict, factor: int) -> dict:
    """The batch's per-pixel buffers at 1/``factor`` resolution: the pixel nearest each low-resolution pixel's centre.

    The screen texture keeps its own resolution (the lookup reads it by NDC); the camera is unchanged.
    """
    if factor == 1:
        return batch
    out = dict(batch)
    for key in IMAGE_KEYS:
        value = batch.get(key)
        if value is None or key == "screen":
            continue
        out[key] = numpy_upsample.point_sampled(value, factor)
    return out


def _arrays(*tensors: torch.Tensor):
    return [tensor.detach().cpu().numpy() for tensor in tensors]


def glass_guide(glass: torch.Tensor) -> torch.Tensor:
    """image_space/upsample.glass_guide of a (N, L, Cg, H, W) tensor."""
    return torch.from_numpy(numpy_upsample.glass_guide(*_arrays(glass))).to(glass.device)


def frame_guide(opaque: torch.Tensor, glass: torch.Tensor) -> torch.Tensor:
    """image_space/upsample.frame_guide of tensors."""
    return torch.from_numpy(numpy_upsample.frame_guide(*_arrays(opaque, glass))).to(opaque.device)


def guided_upsample(low: torch.Tensor, guide: torch.Tensor, factor: int, sigma: float = GUIDE_SIGMA) -> torch.Tensor:
    """image_space/upsample.guided_upsample of ``low`` (N,C,h,w) guided by ``guide`` (N,G,H,W) -> (N,C,H,W) on
    ``low``'s device, in its dtype."""
    if factor == 1:
        return low
    return torch.from_numpy(numpy_upsample.guided_upsample(*_arrays(low, guide), factor, sigma)).to(low.device)
