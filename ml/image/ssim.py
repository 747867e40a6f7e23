"""Gaussian-window SSIM map (scikit-image's definition), differentiable: R's loss and the image metrics share it."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...errors import SsnrbError

SSIM_K1, SSIM_K2 = 0.01, 0.03


class ImageMetricError(SsnrbError, ValueError):
    """Input a metric cannot take (NaN, wrong shape ...): raised before any library sees it."""


SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5


def gaussian_kernel(sigma: float = SSIM_SIGMA, truncate: float = SSIM_TRUNCATE, dtype=torch.float64) -> torch.Tensor:
    """scipy.ndimage's 1-D Gaussian: radius int(truncate * sigma + 0.5), normalised to sum 1."""
    radius = int(truncate * sigma + 0.5)
    x = torch.arange(-radius, radius + 1, dtype=dtype)
    weights = torch.exp(-0.5 * (x / sigma) ** 2)
    return weights / weights.sum()


def _symmetric_indices(length: int, radius: int, device) -> torch.Tensor:
    # scipy's 'reflect' (d c b a | a b c d | d c b a), for any radius
    index = torch.arange(-radius, length + radius, device=device) % (2 * length)
    return torch.where(index < length, index, 2 * length - 1 - index)


def gaussian_filter(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian of (B,C,H,W) with scipy-'reflect' borders (output the same size)."""
    radius = (kernel.numel() - 1) // 2
    channels = x.shape[1]
    kernel = kernel.to(device=x.device, dtype=x.dtype)
    x = x.index_select(-1, _symmetric_indices(x.shape[-1], radius, x.device))
    x = F.conv2d(x, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
    x = x.index_select(-2, _symmetric_indices(x.shape[-2], radius, x.device))
    return F.conv2d(x, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)


def ssim_map(a: torch.Tensor, b: torch.Tensor, data_range: float = 1.0, sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Per-pixel, per-channel SSIM (B,C,H,W) of (B,C,H,W) tensors; differentiable (used by R's loss)."""
    kernel = gaussian_kernel(sigma, dtype=a.dtype)
    if min(a.shape[-2:]) < kernel.numel():
        raise ImageMetricError(f"SSIM needs images of at least {kernel.numel()}x{kernel.numel()} pixels, "
                               f"got {tuple(a.shape[-2:])}")
    mu_a, mu_b = gaussian_filter(a, kernel), gaussian_filter(b, kernel)
    var_a = gaussian_filter(a * a, kernel) - mu_a * mu_a
    var_b = gaussian_filter(b * b, kernel) - mu_b * mu_b
    cov = gaussian_filter(a * b, kernel) - mu_a * mu_b
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))


