"""Scene variation: (variation spec, base seed, frame index) -> scene state. No bpy.

The spec and the state are plain dicts (JSON-ready), gathered from and applied to
Blender elsewhere, so frame i is the same whether it is rendered alone, in a shard or in
a full run: its random stream depends on (base seed, i) only.
"""

from __future__ import annotations

import math

import numpy as np

from ..formats.contract import frame_seed


def _uniform(rng: np.random.Generator, low, high):
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    return (low + (high - low) * rng.random(low.shape)).tolist()


def orbit_location(target, radius: float, azimuth: float, elevation: float) -> list[float]:
    """Azimuth 0 looks from -Y (Blender's front view), elevation from the XY plane."""
    return [
        target[0] + radius * math.sin(azimuth) * math.cos(elevation),
        target[1] - radius * math.cos(azimuth) * math.cos(elevation),
        target[2] + radius * math.sin(elevation),
    ]


def sample_state(spec: dict, base_seed: int, frame_index: int) -> dict:
    """Draw every varied quantity of one frame in a fixed order (objects sorted by name)."""
    seed = frame_seed(base_seed, frame_index)
    rng = np.random.default_rng(seed)
    state: dict = {"frame_index": frame_index, "seed": seed, "objects": {}, "lights": {}}

    camera = spec["camera"]
    if camera["mode"] == "ORBIT":
        radius = _uniform(rng, camera["radius"][0], camera["radius"][1])
        azimuth = _uniform(rng, camera["azimuth"][0], camera["azimuth"][1])
        elevation = _uniform(rng, camera["elevation"][0], camera["elevation"][1])
        state["camera"] = {"location": orbit_location(camera["target"], radius, azimuth, elevation),
                           "look_at": list(camera["target"])}
    elif camera["mode"] == "PATH":
        start, end = camera["frame_range"]
        state["camera"] = {"timeline_frame": start + frame_index % (end - start + 1)}
    else:
        state["camera"] = {}

    for name in sorted(spec["movables"]):
        ranges = spec["movables"][name]
        state["objects"][name] = {
            "location": _uniform(rng, ranges["location_min"], ranges["location_max"]),
            "rotation_euler": _uniform(rng, ranges["rotation_min"], ranges["rotation_max"]),
        }
    for name in sorted(spec["lights"]):
        ranges = spec["lights"][name]
        state["lights"][name] = {
            "energy": _uniform(rng, ranges["energy"][0], ranges["energy"][1]),
            "color": _uniform(rng, ranges["color_min"], ranges["color_max"]),
            "location": _uniform(rng, ranges["location_min"], ranges["location_max"]),
        }
    return state
