"""The glass layers packed into depth peels, in numpy: what the Blender side feeds a B that packs its glass.

A B whose config has ``glass_slots`` packs its glass layers before the per-layer net
(ml/models/blocks.glass_slots says how and why); its ONNX graph packs all L layers into L slots,
and packing packed layers changes nothing. So the preview packs first, here, down to as many
slots as glass fronts overlap, and B's per-layer net runs that many times instead of once per
glass object.
"""

from __future__ import annotations

import numpy as np

from ..formats.frames import GLASS_INPUT_LAYOUT, layout_slice

_COVERAGE = layout_slice(GLASS_INPUT_LAYOUT, "coverage").start
_FRONT_POSITION = layout_slice(GLASS_INPUT_LAYOUT, "front.position")
_VIEW_DIRECTION = layout_slice(GLASS_INPUT_LAYOUT, "view_direction")
_UNCOVERED = np.float32(1e4)  # an uncovered layer's depth key, as ml/models/blocks._UNCOVERED


def glass_slots(glass: np.ndarray) -> np.ndarray:
    """(N, L, C, H, W) or one frame's (L, C, H, W) glass layers -> (.., K, C, H, W), K the most glass
    fronts over any pixel (at least 1): slot k is each pixel's k-th nearest covering layer, zeros
    where fewer cover."""
    glass = np.asarray(glass)
    if glass.ndim == 4:
        return glass_slots(glass[None])[0]
    covered = glass[:, :, _COVERAGE] > 0
    depth = (glass[:, :, _FRONT_POSITION] * glass[:, :, _VIEW_DIRECTION]).sum(2)
    order = np.argsort(np.where(covered, depth, _UNCOVERED), axis=1, kind="stable")
    order = order[:, :max(int(covered.sum(1).max(initial=0)), 1)]
    index = np.broadcast_to(order[:, :, None], order.shape[:2] + glass.shape[2:3] + order.shape[2:])
    slots = np.take_along_axis(glass, index, axis=1)
    return slots * np.take_along_axis(covered, order, axis=1)[:, :, None].astype(glass.dtype)
