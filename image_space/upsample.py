"""A network run at a lower internal resolution: the rule that picks the factor, and the joint bilateral upsampling.

A network trained on a W-px export sees the scene at W px; run on a larger image it sees smaller features than it
learned. So B and R run on every ``factor``-th pixel of the G-buffers, the factor being the image's larger side over
the training resolution (``internal_factor``), and what they output returns to full resolution by joint bilateral
upsampling (Kopf et al., *Joint bilateral upsampling*, SIGGRAPH 2007) guided by full-resolution G-buffers: each pixel
takes the low-resolution values of its 3x3 neighbours, weighted by a bilinear tent in low-resolution pixels times
exp(-|guide - guide_low|^2 / (2 sigma^2)), so a value never leaks across a glass silhouette or a crease.
G-buffers are point-sampled, not averaged: a mean of positions across an edge is a point on no surface.

Numpy, for both sides: the preview runs it without torch, ml/refraction/upsample.py wraps it for tensors.
"""

from __future__ import annotations

import numpy as np

from ..formats.frames import GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT, layout_slice

# the range weight's width in normalised scene units (positions) and normal differences; a 64-px
# pixel of the bunny is ~0.03 of the box
GUIDE_SIGMA = 0.05
_FRONT_POSITION = layout_slice(GLASS_INPUT_LAYOUT, "front.position")
_FRONT_NORMAL = layout_slice(GLASS_INPUT_LAYOUT, "front.normal")
_COVERAGE = layout_slice(GLASS_INPUT_LAYOUT, "coverage")
_OPAQUE_POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
_OPAQUE_NORMAL = layout_slice(OPAQUE_INPUT_LAYOUT, "normal")
_OPAQUE_COVERAGE = layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")


def internal_factor(height: int, width: int, trained_resolution: int) -> int:
    """The internal-resolution factor of a network trained at ``trained_resolution`` px run on a height x width
    image: its larger side over the training resolution, rounded (1 at the training size or below)."""
    if trained_resolution <= 0:
        return 1
    return max(1, round(max(height, width) / trained_resolution))


def point_sampled(image: np.ndarray, factor: int) -> np.ndarray:
    """(..., H, W) -> (..., ceil((H - factor // 2) / factor), ...): the pixel nearest each low-resolution pixel's
    centre (pixel j * factor + factor // 2)."""
    if factor == 1:
        return image
    start = factor // 2
    return image[..., start::factor, start::factor]


def glass_guide(glass: np.ndarray) -> np.ndarray:
    """(N, 7, H, W) from glass (N, L, Cg, H, W): the coverage-weighted sums over layers of the glass front position
    and normal, and the layer count (scaled so a silhouette weighs like a large jump in position). Continuous
    inside an object, a jump at every silhouette and crease, whatever the layer order."""
    coverage = glass[:, :, _COVERAGE]
    return np.concatenate([(glass[:, :, _FRONT_POSITION] * coverage).sum(1),
                           (glass[:, :, _FRONT_NORMAL] * coverage).sum(1),
                           coverage.sum(1) * (4 * GUIDE_SIGMA)], axis=1)


class GlassGuide:
    """glass_guide's channels read at the pixels guided_upsample asks for, not made for the whole frame: at 1920x1080
    its 7 channels are 58 MB, of which the upsampling reads the glass pixels' and the low-resolution grid's."""

    def __init__(self, glass: np.ndarray):
        self.glass = np.asarray(glass)  # (N, L, Cg, H, W)
        n, _, _, height, width = self.glass.shape
        self.shape = (n, 7, height, width)

    def at(self, flat: np.ndarray) -> np.ndarray:
        """(7, M): the guide at ``flat`` indices of the (N, H, W) frame, equal to glass_guide's values there."""
        n, layers, channels, height, width = self.glass.shape
        frame, pixel = np.divmod(np.asarray(flat, np.int64), height * width)
        picked = self.glass.reshape(n, layers, channels, height * width)[frame, :, :, pixel]  # (M, L, Cg)
        picked = picked.transpose(1, 2, 0)[:, :, None]  # (L, Cg, 1, M): glass_guide's axes, a frame of M pixels
        return glass_guide(picked[None])[0, :, 0]


def frame_guide(opaque: np.ndarray, glass: np.ndarray) -> np.ndarray:
    """(N, 14, H, W): the opaque surface's position, normal and coverage beside ``glass_guide``: R's shading
    changes at opaque silhouettes and creases as well as at the glass's."""
    coverage = opaque[:, _OPAQUE_COVERAGE]
    return np.concatenate([opaque[:, _OPAQUE_POSITION] * coverage, opaque[:, _OPAQUE_NORMAL] * coverage,
                           coverage * (4 * GUIDE_SIGMA), glass_guide(glass)], axis=1)


def guided_upsample(low: np.ndarray, guide, factor: int, sigma: float = GUIDE_SIGMA,
                    where: np.ndarray | None = None, low_weight: np.ndarray | None = None,
                    compact: bool = False) -> np.ndarray:
    """Joint bilateral upsampling of ``low`` (N, C, h, w), ``point_sampled`` at ``factor`` from an image the size of
    ``guide`` (N, G, H, W, or a GlassGuide), to (N, C, H, W), in ``low``'s dtype. ``low_weight`` (N, h, w): a weight
    per low-resolution value (0 where it has none). Where every neighbour's weight vanishes, and outside ``where``
    ((N, H, W) or (H, W) bool: the pixels that need it), the low-resolution value of the pixel's cell stands.
    ``compact``: only the ``where`` pixels' values, (C, M) in np.nonzero's order, no frame-sized array made."""
    n, channels, h, w = low.shape
    height, width = guide.shape[-2:]
    if factor == 1 and not compact:
        return low
    start = factor // 2
    chosen = np.ones((n, height, width), bool) if where is None else np.broadcast_to(where, (n, height, width))
    frame, row, col = np.nonzero(chosen)
    if factor == 1:
        return np.ascontiguousarray(low[frame, :, row, col].T)
    dtype = low.dtype
    guides = guide.shape[1]
    cell_row, cell_col = row // factor, col // factor
    if compact:  # the cell's value (nearest) of the chosen pixels only
        result = np.ascontiguousarray(low[frame, :, np.minimum(cell_row, h - 1), np.minimum(cell_col, w - 1)].T)
    else:
        cell_rows = np.minimum(np.arange(height) // factor, h - 1)
        cell_cols = np.minimum(np.arange(width) // factor, w - 1)
        result = np.take(np.take(low, cell_rows, axis=2), cell_cols, axis=3)  # the cell's value (nearest); C-ordered
    if not len(frame):
        return result
    here = (frame * height + row) * width + col
    # the guide at the low-resolution grid's pixels and at the chosen ones, (G, pixels): channels first, the pixels
    # on the last axis (numpy's loops are slow over a short last axis)
    if isinstance(guide, GlassGuide):
        guide_at = guide.at
    else:
        flat_guide = guide.transpose(1, 0, 2, 3).reshape(guides, -1)  # a view for one frame

        def guide_at(flat):
            return np.take(flat_guide, flat, axis=1)
    grid = np.arange(n)[:, None, None] * height * width + (np.arange(start, height, factor)[:, None] * width
                                                           + np.arange(start, width, factor))[None]
    guide_low = guide_at(grid.reshape(-1)).astype(dtype, copy=False)
    guide_here = guide_at(here).astype(dtype, copy=False)
    values_low = np.ascontiguousarray(low.transpose(1, 0, 2, 3)).reshape(channels, -1)
    weight_low = None if low_weight is None else np.asarray(low_weight, dtype).reshape(n * h * w)
    # low-resolution pixel j holds full-resolution pixel j * factor + start; pixel i lies at (i - start) / factor
    u, v = ((row - start) / factor - cell_row).astype(dtype), ((col - start) / factor - cell_col).astype(dtype)
    scale = dtype.type(-1.0 / (2 * sigma * sigma))
    numerator = np.zeros((channels, len(frame)), dtype)
    denominator = np.zeros(len(frame), dtype)
    one = dtype.type(1.0)
    for dy in (-1, 0, 1):
        j = cell_row + dy
        tent_rows = np.where((j >= 0) & (j < h), np.maximum(0, one - np.abs(u - dy)), 0).astype(dtype, copy=False)
        for dx in (-1, 0, 1):
            k = cell_col + dx
            tent = tent_rows * np.where((k >= 0) & (k < w), np.maximum(0, one - np.abs(v - dx)), 0).astype(dtype)
            near = np.flatnonzero(tent > 0)  # factor 2 never reaches the second cell, a sample only its own
            if not len(near):
                continue
            index = (frame[near] * h + np.minimum(np.maximum(j[near], 0), h - 1)) * w \
                + np.minimum(np.maximum(k[near], 0), w - 1)
            distance = np.zeros(len(near), dtype)
            for g in range(guides):
                difference = guide_here[g, near] - guide_low[g, index]
                distance += difference * difference
            weight = tent[near] * np.exp(distance * scale)
            if weight_low is not None:
                weight = weight * weight_low[index]
            for c in range(channels):
                numerator[c, near] += weight * values_low[c, index]
            denominator[near] += weight
    kept = np.flatnonzero(denominator > 1e-8)
    smooth = numerator[:, kept] / denominator[kept]
    if compact:
        result[:, kept] = smooth
    elif n == 1:
        flat = result.reshape(channels, height * width)  # a view: np.take's result is C-ordered
        flat[:, here[kept]] = smooth
    else:
        result[frame[kept], :, row[kept], col[kept]] = smooth.T
    return result
