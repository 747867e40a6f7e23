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


def nearest_first(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth peels of (N, L, ...) depths (+inf where a layer covers nothing): -> (layer (N, K, ...), present
    (N, K, ...)), layer[:, k] each place's k-th nearest covering layer, K the most that cover any place (at least
    1). A few argmins over the layers, not a sort of all of them; ties go to the lower layer. The analytic
    prior's march reads its glass fronts in this order too (analytic_prior._Buffers)."""
    peels = max(int(np.isfinite(depth).sum(1).max(initial=0)), 1)
    remaining, order, present = depth.copy(), [], []
    for _ in range(peels):
        nearest = remaining.argmin(1)[:, None]
        order.append(nearest)
        present.append(np.isfinite(np.take_along_axis(remaining, nearest, axis=1)))  # not a layer taken already
        np.put_along_axis(remaining, nearest, np.inf, axis=1)
    return np.concatenate(order, axis=1), np.concatenate(present, axis=1)


def glass_slots(glass: np.ndarray) -> np.ndarray:
    """(N, L, C, H, W) or one frame's (L, C, H, W) glass layers -> (.., K, C, H, W), K the most glass
    fronts over any pixel (at least 1): slot k is each pixel's k-th nearest covering layer, zeros
    where fewer cover."""
    glass = np.asarray(glass)
    if glass.ndim == 4:
        return glass_slots(glass[None])[0]
    return glass_peels(glass)[0]


def glass_peels(glass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """glass_slots' depth peels of (N, L, C, H, W) per-object layers and each peel's object: -> (peels
    (N, K, C, H, W), glass slot (N, K, H, W), -1 where a peel holds nothing): the inputs a frame whose glass is
    stored as peels gives (formats/frames.generator_inputs), for the prior's tests."""
    glass = np.asarray(glass)
    depth = (glass[:, :, _FRONT_POSITION] * glass[:, :, _VIEW_DIRECTION]).sum(2)
    order, present = nearest_first(np.where(glass[:, :, _COVERAGE] > 0, depth, np.inf))
    index = np.broadcast_to(order[:, :, None], order.shape[:2] + glass.shape[2:3] + order.shape[2:])
    peels = np.take_along_axis(glass, index, axis=1) * present[:, :, None].astype(glass.dtype)
    return peels, np.where(present, order, -1)


def per_object(peels: np.ndarray, slot: np.ndarray, objects: int) -> np.ndarray:
    """(K, C, H, W) depth peels and each peel's glass slot (K, H, W; -1 where empty) -> the (objects, C, H, W)
    per-object layers they were packed from: what a B without packing (one pass per object) takes."""
    peels, slot = np.asarray(peels), np.asarray(slot)
    if objects == 1 and len(peels) == 1:  # one object: its one peel is its layer (zeros where it is absent)
        return peels
    layers = np.zeros((objects,) + peels.shape[1:], peels.dtype)
    for k in range(len(peels)):
        rows, columns = np.nonzero(slot[k] >= 0)
        layers[slot[k][rows, columns], :, rows, columns] = peels[k][:, rows, columns].T
    return layers
