"""World to screen (paper Eq. 6) and the bilinear screen-texture lookup T, in torch.

Conventions are those of formats/contract.py and formats/camera.py: clip = P @ V @ [p, 1],
NDC = clip.xy / clip.w with x right, y up, [-1, 1] spanning the image's outer pixel
edges; image row 0 is the top row. Everything is differentiable and finite for any
finite input: points behind the camera get a clamped w and are flagged, never NaN.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# w at or below this is "behind the camera": the point cannot be projected.
MIN_CLIP_W = 1e-4
# Far off-screen NDC carry no information for a lookup; clamping keeps them finite.
NDC_LIMIT = 4.0


def clip_coordinates(points_world: torch.Tensor, view: torch.Tensor, projection: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) world points -> (B,4,H,W) clip coordinates P V [p, 1]."""
    matrix = torch.matmul(projection, view)  # (B,4,4)
    linear = torch.einsum("bij,bjhw->bihw", matrix[:, :, :3].to(points_world.dtype), points_world)
    return linear + matrix[:, :, 3, None, None].to(points_world.dtype)


def project_to_ndc(points_world: torch.Tensor, view: torch.Tensor, projection: torch.Tensor):
    """(B,3,H,W) world points -> (NDC (B,2,H,W), in_frustum (B,1,H,W) bool).

    in_frustum is False behind the camera (w <= MIN_CLIP_W) and outside [-1, 1]; those
    NDC are finite (clamped to +-NDC_LIMIT) and should be ignored.
    """
    clip = clip_coordinates(points_world, view, projection)
    w = clip[:, 3:4]
    in_front = w > MIN_CLIP_W
    ndc = (clip[:, :2] / w.clamp(min=MIN_CLIP_W)).clamp(-NDC_LIMIT, NDC_LIMIT)
    in_frustum = in_front & (ndc.abs() <= 1.0).all(dim=1, keepdim=True)
    return ndc, in_frustum


def in_front_of_camera(points_world: torch.Tensor, view: torch.Tensor, projection: torch.Tensor) -> torch.Tensor:
    """(B,1,H,W) bool: w > MIN_CLIP_W, i.e. the point has a meaningful NDC (maybe off-screen)."""
    return clip_coordinates(points_world, view, projection)[:, 3:4] > MIN_CLIP_W


def pixel_centre_ndc(batch: int, height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(B,2,H,W) NDC of every pixel centre (as formats/camera.pixel_centre_ndc)."""
    x = (torch.arange(width, device=device, dtype=dtype) + 0.5) / width * 2.0 - 1.0
    y = 1.0 - (torch.arange(height, device=device, dtype=dtype) + 0.5) / height * 2.0
    grid = torch.stack([x[None, :].expand(height, width), y[:, None].expand(height, width)])
    return grid[None].expand(batch, 2, height, width)


def lookup(texture: torch.Tensor, ndc: torch.Tensor) -> torch.Tensor:
    """Bilinear texture (B,C,kH,kW) at NDC (B,2,H,W) -> (B,C,H,W); off-screen reads the border."""
    # grid_sample's (-1, -1) is the top-left corner of the top-left texel with
    # align_corners=False, exactly NDC (-1, +1): so only y flips.
    grid = torch.stack([ndc[:, 0], -ndc[:, 1]], dim=-1).to(texture.dtype)
    return F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)


def oracle(screen: torch.Tensor, target_position: torch.Tensor, view: torch.Tensor, projection: torch.Tensor):
    """The best any screen-space method can do: lookup at Proj(ground-truth target). -> (texture, in_frustum)."""
    ndc, in_frustum = project_to_ndc(target_position, view, projection)
    return lookup(screen, ndc), in_frustum


def identity(screen: torch.Tensor, height: int, width: int):
    """Refraction ignored: lookup at the glass pixel's own centre. -> (texture, in_frustum)."""
    ndc = pixel_centre_ndc(screen.shape[0], height, width, device=screen.device, dtype=screen.dtype)
    in_frustum = torch.ones((screen.shape[0], 1, height, width), dtype=torch.bool, device=screen.device)
    return lookup(screen, ndc), in_frustum


def uv_lookup(object_textures: list[torch.Tensor], uv: torch.Tensor, object_index: torch.Tensor) -> torch.Tensor:
    """Per-object albedo at UV (the CrystalNet R-buffer): textures[k] (3,tH,tW) is object k + 1.

    uv (B,2,H,W) in [0, 1] with v up (texture row 0 is v = 1); object_index (B,1,H,W)
    integer-valued, 0 (background) and unknown indices read black. -> (B,3,H,W).
    """
    batch, _, height, width = uv.shape
    grid = torch.stack([uv[:, 0] * 2.0 - 1.0, 1.0 - uv[:, 1] * 2.0], dim=-1)
    index = object_index.round().long()
    result = torch.zeros((batch, object_textures[0].shape[0] if object_textures else 3, height, width),
                         dtype=uv.dtype, device=uv.device)
    for position, texture in enumerate(object_textures):
        selected = index == position + 1
        if not bool(selected.any()):
            continue
        texture = texture.to(device=uv.device, dtype=uv.dtype)[None].expand(batch, -1, -1, -1)
        sampled = F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)
        result = torch.where(selected, sampled, result)
    return result
