"""A frame's glass layers stored as depth peels: what the G-buffer file holds, whatever the number of glass objects.

The contract's glass layer is per glass slot (``glass{slot}.*``: the surface a camera ray enters and the first back
face after it). Each covers a few pixels of a frame, so a scene of many glass objects wrote 14 mostly empty channels
per object a frame, and the channel count, not the pixels, set what writing and reading a frame cost. Peel k holds, at each pixel, the k-th
nearest glass object's layer there (by the view depth of its front, of its back where the camera is inside it) and
``peel{k}.glass_slot`` its slot + 1 (0: no k-th object there): as many peels as glass objects overlap at one pixel,
and no more. The packing is lossless: unpack gives back every slot's channels exactly. numpy only (no bpy, no torch).
"""

from __future__ import annotations

import numpy as np

from ..errors import SsnrbError
from . import contract

SLOT_CHANNEL = "glass_slot"  # the peel's glass slot + 1, 0 where it holds nothing
LAYER_CHANNELS = contract.channel_names(contract.GLASS_GROUP_SUFFIXES)  # one glass layer's channels, unprefixed


def is_peel_channel(name: str) -> bool:
    return name.startswith("peel") and name.split(".", 1)[0][4:].isdigit()


def holds_peels(channels: dict) -> bool:
    """Whether a frame's named channels hold its glass layers as depth peels: they have no ``glass0.*`` layer (glass
    slots count from 0), whether or not any glass is in view."""
    return "glass0.coverage" not in channels


def peel_channel_names(peels: int) -> list[str]:
    return [f"peel{k}.{name}" for k in range(peels) for name in LAYER_CHANNELS + [SLOT_CHANNEL]]


def peel_count(channels: dict) -> int:
    """How many peels ``channels`` (a G-buffer file's) hold: one past the highest ``peel{k}.`` prefix."""
    found = {int(name.split(".", 1)[0][4:]) for name in channels if is_peel_channel(name)}
    return max(found) + 1 if found else 0


def pack(gbuffer: dict[str, np.ndarray], slots: list[int], view: np.ndarray) -> dict[str, np.ndarray]:
    """``gbuffer`` (contract channels (H, W), ``glass{slot}.*`` for every slot of ``slots``) with its glass layers as
    depth peels (pack_rows), the other channels as they are. A slot is present at a pixel where any of its
    channels is not 0."""
    layer_names = {f"glass{slot}.{name}" for slot in slots for name in LAYER_CHANNELS}
    out = {name: array for name, array in gbuffer.items() if name not in layer_names}
    if not slots:
        return out
    shape = np.shape(gbuffer[f"glass{slots[0]}.coverage"])
    # (S, C, H * W): every slot's channels; then one row per slot present at a pixel
    stack = np.stack([np.stack([np.asarray(gbuffer[f"glass{slot}.{name}"], np.float32).reshape(-1)
                                for name in LAYER_CHANNELS]) for slot in slots])
    slot_index, pixel = np.nonzero((stack != 0).any(1))
    out.update(pack_rows(np.asarray(slots)[slot_index], pixel, stack[slot_index, :, pixel], view, shape))
    return out


def pack_rows(slot: np.ndarray, pixel: np.ndarray, values: np.ndarray, view: np.ndarray,
              shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """The ``peel{k}.*`` channels (``shape``) of glass layer rows: ``slot`` and flat ``pixel`` (R,) of each, its
    LAYER_CHANNELS ``values`` (R, C), at most one row per slot and pixel. Nearest first in the camera ``view`` (4x4
    world-to-view; a row's front, its back where it has no coverage: a camera inside the glass), ties by slot."""
    values = np.asarray(values, np.float32)
    covered = values[:, LAYER_CHANNELS.index("coverage")] > 0.5
    view_row = np.asarray(view, np.float64)[2]

    def depth(side):
        first = LAYER_CHANNELS.index(f"{side}.position.x")
        p = values[:, first:first + 3].astype(np.float64)
        return -(view_row[0] * p[:, 0] + view_row[1] * p[:, 1] + view_row[2] * p[:, 2] + view_row[3])

    order = np.lexsort((slot, np.where(covered, depth("front"), depth("back")), pixel))
    slot, pixel, values = np.asarray(slot)[order], np.asarray(pixel)[order], values[order]
    # each row's place among its pixel's rows, nearest first
    first_of_pixel = np.flatnonzero(np.r_[True, pixel[1:] != pixel[:-1]]) if len(pixel) else np.zeros(0, np.int64)
    rank = np.arange(len(pixel)) - np.repeat(first_of_pixel, np.diff(np.r_[first_of_pixel, len(pixel)]))
    out = {}
    for k in range(int(rank.max(initial=-1)) + 1):
        rows = np.flatnonzero(rank == k)
        peel = np.zeros((len(LAYER_CHANNELS) + 1, shape[0] * shape[1]), np.float32)
        peel[:-1, pixel[rows]] = values[rows].T
        peel[-1, pixel[rows]] = slot[rows].astype(np.float32) + 1
        for c, name in enumerate(LAYER_CHANNELS + [SLOT_CHANNEL]):
            out[f"peel{k}.{name}"] = peel[c].reshape(shape)
    return out


def checked_slots(channels: dict[str, np.ndarray], slots: list[int], source: str = "the G-buffer") -> list[np.ndarray]:
    """Each peel's ``glass_slot`` channel of ``channels`` as int64 slot + 1 (0: empty); raises SsnrbError naming
    ``source`` where a peel names a slot not in ``slots``."""
    out = []
    for k in range(peel_count(channels)):
        # a damaged file's huge or negative values stay outside the slots (and out of int64's overflow)
        slot_plus_one = np.clip(np.rint(channels[f"peel{k}.{SLOT_CHANNEL}"]), -1, 2 ** 31).astype(np.int64)
        unknown = sorted(set(np.unique(slot_plus_one) - 1) - set(slots) - {-1})
        if unknown:
            raise SsnrbError(f"{source}: peel {k} names glass slot(s) {unknown[:6]}, which the manifest "
                                      "does not list; re-export the frame")
        out.append(slot_plus_one)
    return out


def unpack(channels: dict[str, np.ndarray], slots: list[int], source: str = "the G-buffer") -> dict[str, np.ndarray]:
    """``channels`` with its ``peel{k}.*`` channels turned back into every slot's ``glass{slot}.*`` (0 where the
    slot is absent); raises SsnrbError naming ``source`` where a peel names a slot not in ``slots``."""
    out = {name: array for name, array in channels.items() if not is_peel_channel(name)}
    shape = next(iter(channels.values())).shape if channels else (0, 0)
    layers = {slot: np.zeros((len(LAYER_CHANNELS),) + tuple(shape), np.float32) for slot in slots}
    for k, slot_plus_one in enumerate(checked_slots(channels, slots, source)):
        for slot in np.unique(slot_plus_one[slot_plus_one > 0]) - 1:
            where = slot_plus_one == slot + 1
            layer = layers[int(slot)]
            for c, name in enumerate(LAYER_CHANNELS):
                layer[c][where] = channels[f"peel{k}.{name}"][where]
    for slot, layer in layers.items():
        for c, name in enumerate(LAYER_CHANNELS):
            out[f"glass{slot}.{name}"] = layer[c]
    return out
