"""The beauty's pixel filter on the screen texture (ml/image/pixel_filter.py) against a loop over texels written
from the definition: a Blackman-Harris window 3 px wide (Cycles' width 1.5, doubled) centred on the pixel,
texel centres at (t + 0.5) / k px."""

import math

import numpy as np
import pytest
import torch

from ssnrb.ml.image.pixel_filter import BLACKMAN_HARRIS_WIDTH, filtered_albedo, pixel_filtered


def _blackman_harris(x: float, width: float) -> float:
    """The window on [-width/2, width/2] (0 outside), as Cycles' film filter defines it."""
    if abs(x) > width / 2:
        return 0.0
    t = x / width + 0.5
    return (0.35875 - 0.48829 * math.cos(2 * math.pi * t) + 0.14128 * math.cos(4 * math.pi * t)
            - 0.01168 * math.cos(6 * math.pi * t))


def _brute_force(texture: np.ndarray, factor: int, width: float) -> np.ndarray:
    channels, th, tw = texture.shape
    out = np.zeros((channels, th // factor, tw // factor))
    for y in range(th // factor):
        for x in range(tw // factor):
            total, weights = np.zeros(channels), 0.0
            for ty in range(-factor * 2, th + factor * 2):
                for tx in range(-factor * 2, tw + factor * 2):
                    dy, dx = (ty + 0.5) / factor - (y + 0.5), (tx + 0.5) / factor - (x + 0.5)
                    weight = _blackman_harris(dy, width) * _blackman_harris(dx, width)
                    if weight:
                        value = texture[:, min(max(ty, 0), th - 1), min(max(tx, 0), tw - 1)]  # border repeated
                        total += weight * value
                        weights += weight
            out[:, y, x] = total / weights
    return out


@pytest.mark.parametrize("factor", [1, 2, 3, 4])
def test_matches_the_definition_texel_by_texel(factor):
    texture = torch.rand(1, 2, 5 * factor, 4 * factor, generator=torch.Generator().manual_seed(factor),
                         dtype=torch.float64)
    expected = _brute_force(texture[0].numpy(), factor, BLACKMAN_HARRIS_WIDTH)
    assert np.abs(pixel_filtered(texture, factor)[0].numpy() - expected).max() < 1e-12


def test_a_constant_stays_constant_and_an_edge_is_antialiased():
    assert torch.allclose(pixel_filtered(torch.full((1, 3, 32, 32), 0.3), 4), torch.full((1, 3, 8, 8), 0.3))
    edge = torch.zeros(1, 1, 32, 32)
    edge[..., 16:] = 1.0  # a texture edge on a pixel border
    row = pixel_filtered(edge, 4)[0, 0, 4]
    assert float(row[0]) == 0.0 and float(row[-1]) == pytest.approx(1.0, abs=1e-6)
    assert 0.05 < float(row[3]) < 0.5 < float(row[4]) < 0.95  # the filter, wider than a pixel, spills over the border


def test_filtered_albedo_reads_the_screen_texture_at_the_frame_resolution():
    batch = {"screen": torch.rand(2, 3, 64, 64), "glass_mask": torch.zeros(2, 1, 16, 16)}
    assert filtered_albedo(batch).shape == (2, 3, 16, 16)
    with pytest.raises(ValueError, match="not 3 texels per pixel"):
        pixel_filtered(torch.rand(1, 3, 16, 16), 3)
