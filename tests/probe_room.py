"""A cube room open at the top, as the scene probe's tests see it: texel directions and where rays leave it."""

import numpy as np


def equirect_directions(height: int, width: int) -> np.ndarray:
    """Each texel centre's direction in WorldMap's convention, (H, W, 3)."""
    rows, cols = np.mgrid[0:height, 0:width]
    longitude = np.pi - 2 * np.pi * (cols + 0.5) / width
    latitude = np.pi / 2 - np.pi * (rows + 0.5) / height
    return np.stack([np.cos(latitude) * np.cos(longitude), np.cos(latitude) * np.sin(longitude),
                     np.sin(latitude)], -1)


def room_exit(origins: np.ndarray, directions: np.ndarray, half: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Where rays from inside the cube [-half, half]^3 leave it, and whether through its top (+z) face."""
    with np.errstate(divide="ignore"):
        t = np.where(directions > 0, (half - origins) / directions, (-half - origins) / directions)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    face = np.argmin(t, axis=-1)
    reach = np.min(t, axis=-1)
    top = (face == 2) & (directions[..., 2] > 0)
    return origins + reach[..., None] * directions, top
