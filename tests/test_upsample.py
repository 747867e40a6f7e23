"""Guided upsampling of B's output (image_space/upsample.py and its torch wrapper ml/refraction/upsample.py) against a
per-pixel loop written from the definition."""

import math

import numpy as np
import pytest
import torch

from ssnrb.image_space import upsample as numpy_upsample
from ssnrb.ml.refraction.upsample import GUIDE_SIGMA, glass_guide, guided_upsample, point_sampled


def _brute_force(low: np.ndarray, guide: np.ndarray, factor: int, sigma: float) -> np.ndarray:
    """Joint bilateral upsampling pixel by pixel: low pixel (j, k) sits at full pixel (j f + f//2, k f + f//2);
    every low pixel within one low pixel of a full pixel weighs tent(dy) tent(dx) exp(-|g - g_low|^2 / 2 sigma^2)."""
    channels, h, w = low.shape
    start = factor // 2
    out = np.zeros((channels,) + guide.shape[-2:])
    for y in range(guide.shape[-2]):
        for x in range(guide.shape[-1]):
            total, weights = np.zeros(channels), 0.0
            for j in range(h):
                for k in range(w):
                    dy, dx = (y - start) / factor - j, (x - start) / factor - k
                    spatial = max(0.0, 1 - abs(dy)) * max(0.0, 1 - abs(dx))
                    if spatial == 0.0:
                        continue
                    sample = guide[:, j * factor + start, k * factor + start]
                    weight = spatial * math.exp(-((guide[:, y, x] - sample) ** 2).sum() / (2 * sigma * sigma))
                    total += weight * low[:, j, k]
                    weights += weight
            if weights > 1e-8:
                out[:, y, x] = total / weights
            else:  # the sample of the pixel's cell
                out[:, y, x] = low[:, min(y // factor, h - 1), min(x // factor, w - 1)]
    return out


@pytest.mark.parametrize("factor", [2, 4])
def test_matches_the_definition_pixel_by_pixel(factor):
    generator = torch.Generator().manual_seed(factor)
    low = torch.rand(1, 3, 6, 5, generator=generator, dtype=torch.float64)
    guide = torch.zeros(1, 2, 6 * factor, 5 * factor, dtype=torch.float64)
    guide[:, 0, :, 2 * factor + 1:] = 1.0  # a silhouette through the middle of a low pixel's cell
    guide[:, 1] = torch.rand(6 * factor, 5 * factor, generator=generator, dtype=torch.float64) * 0.1
    expected = _brute_force(low[0].numpy(), guide[0].numpy(), factor, GUIDE_SIGMA)
    result = guided_upsample(low, guide, factor)[0].numpy()
    assert np.abs(result - expected).max() < 1e-9


def test_linear_values_are_reproduced_and_nothing_leaks_across_a_silhouette():
    y, x = torch.meshgrid(torch.linspace(-1, 1, 64), torch.linspace(-1, 1, 64), indexing="ij")
    linear = (0.5 * x + 0.2 * y)[None, None]
    flat_guide = torch.zeros(1, 1, 64, 64)
    for factor in (2, 4):
        up = guided_upsample(linear[..., factor // 2::factor, factor // 2::factor], flat_guide, factor)
        assert float((up - linear)[..., 4:-4, 4:-4].abs().max()) < 1e-6  # bilinear is exact on a plane
        assert torch.equal(up[..., factor // 2::factor, factor // 2::factor],
                           linear[..., factor // 2::factor, factor // 2::factor])
    step = (x > 0.01).float()[None, None]  # values and guide jump together (a glass silhouette)
    for factor in (2, 4):
        up = guided_upsample(step[..., factor // 2::factor, factor // 2::factor], step, factor)
        assert float((up - step).abs().max()) < 1e-6
        plain = guided_upsample(step[..., factor // 2::factor, factor // 2::factor], flat_guide, factor)
        assert float((plain - step).abs().max()) > 0.2  # without the guide the edge blurs: the guide is what holds it


def test_point_sampling_keeps_the_screen_texture_and_factor_one_is_the_identity():
    batch = {"opaque": torch.rand(1, 14, 8, 8), "glass": torch.rand(1, 2, 17, 8, 8), "glass_mask": torch.ones(1, 1, 8, 8),
             "screen": torch.rand(1, 3, 32, 32), "V": torch.eye(4)[None]}
    low = point_sampled(batch, 4)
    assert low["opaque"].shape[-2:] == (2, 2) and low["glass"].shape[-2:] == (2, 2)
    assert torch.equal(low["opaque"][..., 1, 0], batch["opaque"][..., 6, 2])
    assert low["screen"] is batch["screen"] and low["V"] is batch["V"]
    assert point_sampled(batch, 1) is batch
    assert glass_guide(batch["glass"]).shape == (1, 7, 8, 8)


@pytest.mark.parametrize("size, factor", [((13, 11), 2), ((14, 21), 4), ((36, 64), 30)])
def test_sizes_the_factor_does_not_divide_match_the_definition(size, factor):
    """The preview's factor is its size over B's training resolution (1920x1080 over 64 px: 30), which need not
    divide the image: the last cells are partial."""
    rng = np.random.default_rng(factor)
    guide = rng.random((2,) + size) * 0.1
    guide[0, :, size[1] // 2:] += 1.0
    low = rng.random((3,) + numpy_upsample.point_sampled(guide, factor).shape[-2:])
    expected = _brute_force(low, guide, factor, GUIDE_SIGMA)
    result = numpy_upsample.guided_upsample(low[None], guide[None], factor)[0]
    assert result.shape == (3,) + size
    assert np.abs(result - expected).max() < 1e-9


def test_only_the_pixels_asked_for_are_upsampled_and_the_rest_keep_their_cell_value():
    rng = np.random.default_rng(3)
    guide, low = rng.random((1, 2, 20, 24)) * 0.1, rng.random((1, 3, 5, 6))
    where = np.zeros((20, 24), bool)
    where[3:11, 5:17] = True
    everywhere = numpy_upsample.guided_upsample(low, guide, 4)
    some = numpy_upsample.guided_upsample(low, guide, 4, where=where)
    assert np.array_equal(some[..., where], everywhere[..., where])
    cells = low[..., np.arange(20) // 4, :][..., np.arange(24) // 4]
    assert np.array_equal(some[..., ~where], cells[..., ~where])
    assert np.abs(everywhere - cells)[..., ~where].max() > 0.05  # the rest would have changed, had it been asked for
    assert numpy_upsample.guided_upsample(low.astype(np.float32), guide, 4).dtype == np.float32


@pytest.mark.parametrize("factor", [1, 3, 7])
def test_a_guide_read_at_the_pixels_and_a_compact_answer_equal_the_whole_frames(factor):
    """The preview's large frames: GlassGuide reads glass_guide's channels at the pixels asked for, and ``compact``
    answers the ``where`` pixels only; both give the frame-sized path's values, bit for bit (weighted samples too)."""
    rng = np.random.default_rng(factor)
    glass = rng.random((2, 3, 17, 19, 23)).astype(np.float32)
    glass[:, :, 13] = rng.random((2, 3, 19, 23)) > 0.4  # coverage (formats/frames.GLASS_INPUT_LAYOUT)
    guide = numpy_upsample.glass_guide(glass)
    flat = rng.choice(2 * 19 * 23, 50, replace=False)
    assert np.array_equal(numpy_upsample.GlassGuide(glass).at(flat),
                          guide.transpose(1, 0, 2, 3).reshape(7, -1)[:, flat])
    low_shape = (2, 4) + numpy_upsample.point_sampled(guide, factor).shape[-2:]
    low, weight = rng.random(low_shape).astype(np.float32), (rng.random((2,) + low_shape[-2:]) > 0.3).astype(np.float32)
    where = rng.random((2, 19, 23)) > 0.5
    whole = numpy_upsample.guided_upsample(low, guide, factor, where=where, low_weight=weight)
    lazy = numpy_upsample.guided_upsample(low, numpy_upsample.GlassGuide(glass), factor, where=where, low_weight=weight)
    assert np.array_equal(lazy, whole)
    compact = numpy_upsample.guided_upsample(low, numpy_upsample.GlassGuide(glass), factor, where=where,
                                             low_weight=weight, compact=True)
    assert np.array_equal(compact, whole.transpose(1, 0, 2, 3)[:, where])


def test_the_internal_factor_is_the_larger_side_over_the_training_resolution():
    factor = numpy_upsample.internal_factor
    assert factor(144, 256, 64) == 4 and factor(256, 256, 64) == 4 and factor(1080, 1920, 64) == 30
    assert factor(64, 64, 64) == 1 and factor(32, 48, 64) == 1 and factor(512, 288, 128) == 4
    assert factor(256, 256, 0) == 1  # a run that does not say what it was trained at runs at full resolution
