"""Any image form the metrics take ((3,H,W) or (B,3,H,W) tensor, (H,W,3) array, masks) as (B,C,H,W) float64."""

from __future__ import annotations

import numpy as np
import torch

from .ssim import ImageMetricError


def as_batch(image, dtype=torch.float64) -> torch.Tensor:
    """(3,H,W)/(B,3,H,W) tensor or (H,W,3) numpy -> (B,C,H,W) tensor."""
    if isinstance(image, np.ndarray):
        if image.ndim != 3:
            raise ImageMetricError(f"expected an HxWxC image, got shape {image.shape}")
        image = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))
    if not isinstance(image, torch.Tensor):
        raise ImageMetricError(f"expected a tensor or numpy array, got {type(image).__name__}")
    if image.ndim == 3:
        image = image[None]
    if image.ndim != 4:
        raise ImageMetricError(f"expected (C,H,W) or (B,C,H,W), got shape {tuple(image.shape)}")
    return image.to(dtype)


def as_mask(mask, like: torch.Tensor) -> torch.Tensor:
    """(H,W), (1,H,W), (B,1,H,W) or numpy of those -> bool (B,1,H,W) matching ``like``."""
    if isinstance(mask, np.ndarray):
        mask = torch.from_numpy(np.ascontiguousarray(mask))
    mask = mask.to(like.device)
    while mask.ndim < 4:
        mask = mask[None]
    mask = mask > 0.5 if mask.dtype != torch.bool else mask
    if mask.shape[-2:] != like.shape[-2:]:
        raise ImageMetricError(f"mask is {tuple(mask.shape[-2:])}, image is {tuple(like.shape[-2:])}")
    return mask.expand(like.shape[0], 1, *like.shape[-2:])


def _pair(a, b) -> tuple[torch.Tensor, torch.Tensor]:
    a, b = as_batch(a), as_batch(b)
    if a.shape != b.shape:
        raise ImageMetricError(f"images differ in shape: {tuple(a.shape)} and {tuple(b.shape)}")
    return a, b
