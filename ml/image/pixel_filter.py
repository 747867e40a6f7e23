"""The beauty's pixel filter applied to the supersampled screen texture: an albedo antialiased like the path-traced image.

The exporter's data passes are point samples (one sample, a box filter of 0.01 px), while the
beauty keeps the scene's pixel filter, Cycles' default Blackman-Harris of width 1.5, which
Cycles evaluates over twice that width (a 3-px support). An image
factored as albedo x shading must multiply an albedo filtered the same way, or every texture
edge of the point-sampled albedo shows in the shading R has to predict. The screen texture
(the opaque albedo at k x the resolution) is filtered here with that kernel down to the
frame's resolution.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

CYCLES_FILTER_WIDTH = 1.5  # scene.cycles.filter_width, the default
# Cycles doubles the width setting for its Blackman-Harris filter: the window's support in pixels. A
# fit of albedo x smoothed shading to the bunny's beauty agrees (bench/results/design_choices.md)
BLACKMAN_HARRIS_WIDTH = 2 * CYCLES_FILTER_WIDTH
_BLACKMAN_HARRIS = (0.35875, 0.48829, 0.14128, 0.01168)


def blackman_harris_taps(factor: int, width: float = BLACKMAN_HARRIS_WIDTH) -> tuple[torch.Tensor, int]:
    """1-D weights over the texels of a pixel's footprint (summing to 1) and the margin m of texels each side.

    Texel j of pixel p is texel p * factor + j (j from -m to factor + m - 1); its centre lies
    (j + 0.5 - factor / 2) / factor pixels from the pixel's centre.
    """
    half = width / 2
    margin = max(0, math.ceil(half * factor - factor / 2))
    offsets = (torch.arange(-margin, factor + margin, dtype=torch.float64) + 0.5 - factor / 2) / factor
    t = (offsets + half) / width
    a0, a1, a2, a3 = _BLACKMAN_HARRIS
    weights = a0 - a1 * torch.cos(2 * math.pi * t) + a2 * torch.cos(4 * math.pi * t) - a3 * torch.cos(6 * math.pi * t)
    weights = torch.where(offsets.abs() <= half, weights, torch.zeros_like(weights))
    return weights / weights.sum(), margin


def pixel_filtered(texture: torch.Tensor, factor: int, width: float = BLACKMAN_HARRIS_WIDTH) -> torch.Tensor:
    """(N,C,kH,kW) texture at ``factor`` = k texels per pixel -> (N,C,H,W), each pixel the Blackman-Harris
    weighted mean of the texels under its filter (the border texels repeated outwards)."""
    if texture.shape[-1] % factor or texture.shape[-2] % factor:
        raise ValueError(f"a {tuple(texture.shape[-2:])} texture is not {factor} texels per pixel")
    taps, margin = blackman_harris_taps(factor, width)
    taps = taps.to(texture.dtype).to(texture.device)
    channels = texture.shape[1]
    padded = F.pad(texture, (margin, margin, margin, margin), mode="replicate")
    rows = F.conv2d(padded, taps.view(1, 1, -1, 1).expand(channels, 1, -1, 1), stride=(factor, 1), groups=channels)
    return F.conv2d(rows, taps.view(1, 1, 1, -1).expand(channels, 1, 1, -1), stride=(1, factor), groups=channels)


def filtered_albedo(batch: dict) -> torch.Tensor:
    """The frame's opaque albedo under the beauty's pixel filter, from its screen texture (N,3,H,W)."""
    screen = batch["screen"].float()
    factor = screen.shape[-1] // batch["glass_mask"].shape[-1]
    return pixel_filtered(screen, factor)
