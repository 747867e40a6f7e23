"""Textures for built-in scenes: checkerboards made here, photographs shipped by scikit-image."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import bpy
import numpy as np

from ...errors import SsnrbError

PHOTOS = ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg")


def checker_pixels(size: int, squares: int, first=(0.92, 0.86, 0.25), second=(0.12, 0.22, 0.62)) -> np.ndarray:
    cells = (np.arange(size) * squares // size) % 2
    pattern = (cells[:, None] ^ cells[None, :]).astype(bool)
    return np.where(pattern[..., None], np.array(second), np.array(first)).astype(np.float32)


def image_from_pixels(name: str, pixels: np.ndarray):
    """pixels: HxWx3 in [0,1], row 0 at the top; packed into the .blend."""
    height, width = pixels.shape[:2]
    image = bpy.data.images.new(name, width, height, alpha=False)
    rgba = np.concatenate([pixels[::-1], np.ones((height, width, 1), np.float32)], axis=-1)
    image.pixels.foreach_set(rgba.reshape(-1))
    image.pack()
    return image


def checker_image(name: str, squares: int, size: int = 512):
    return image_from_pixels(name, checker_pixels(size, squares))


def photo_path(file_name: str) -> Path | None:
    """The photograph as scikit-image ships it, or None where it is not installed."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "data" / file_name
    return path if path.is_file() else None


def load_image(path: str | Path, name: str | None = None):
    path = Path(path)
    if not path.is_file():
        raise SsnrbError(f"texture {path} not found")
    try:
        image = bpy.data.images.load(str(path.resolve()))
    except RuntimeError as error:
        raise SsnrbError(f"texture {path} could not be read by Blender ({error})")
    if image.size[0] == 0 or image.size[1] == 0:
        raise SsnrbError(f"texture {path} has no pixels")
    image.name = name or path.stem
    image.pack()
    return image


def photo_or_checker(file_name: str, squares: int = 12):
    """A shipped photograph where scikit-image is installed, else a checkerboard (said so in the name)."""
    path = photo_path(file_name)
    if path is not None:
        return load_image(path, f"photo_{Path(file_name).stem}")
    return checker_image(f"checker{squares}_instead_of_{Path(file_name).stem}", squares)
