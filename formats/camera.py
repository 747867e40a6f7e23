"""Camera conventions in numpy (the torch projection in ml/refraction/projection.py follows the same)."""

from __future__ import annotations

import numpy as np


def pixel_centre_ndc(height: int, width: int, offset=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """NDC (x right, y up) of every pixel centre, moved by ``offset`` (columns, rows) pixels; row 0 is the top
    row. Each HxW."""
    cols = (np.arange(width, dtype=np.float64) + 0.5 + offset[0]) / width * 2.0 - 1.0
    rows = 1.0 - (np.arange(height, dtype=np.float64) + 0.5 + offset[1]) / height * 2.0
    return np.broadcast_to(cols[None, :], (height, width)), np.broadcast_to(rows[:, None], (height, width))


def project_points(view: np.ndarray, projection: np.ndarray, points: np.ndarray):
    """World points (..., 3) -> (NDC (..., 2), clip w (...,)). w <= 0 means behind the camera."""
    points = np.asarray(points, dtype=np.float64)
    homogeneous = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)
    clip = homogeneous @ (np.asarray(projection, dtype=np.float64) @ np.asarray(view, dtype=np.float64)).T
    w = clip[..., 3]
    safe_w = np.where(np.abs(w) > 1e-12, w, 1e-12)
    return clip[..., :2] / safe_w[..., None], w


def ndc_to_pixel(ndc: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """NDC -> continuous (row, column) with pixel centres at integer + 0.5."""
    column = (ndc[..., 0] + 1.0) * 0.5 * width
    row = (1.0 - ndc[..., 1]) * 0.5 * height
    return row, column


def camera_ray_directions(view: np.ndarray, projection: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """World-space origin (3,) and unit directions (H, W, 3) of the rays through pixel centres."""
    _, directions = pixel_rays(view, projection, height, width)
    origin = np.linalg.inv(np.asarray(view, dtype=np.float64))[:3, 3]
    return origin, directions


def pixel_rays(view: np.ndarray, projection: np.ndarray, height: int, width: int,
               offset=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-space origins on the near plane and unit directions (each H, W, 3) of the rays through pixel
    centres (moved by ``offset`` pixels: pixel_centre_ndc), as a renderer casts them: from one eye for a
    perspective camera, parallel for an orthographic one, none of them nearer than the clip start."""
    x, y = pixel_centre_ndc(height, width, offset)
    inverse = np.linalg.inv(np.asarray(projection, dtype=np.float64) @ np.asarray(view, dtype=np.float64))
    near = np.stack([x, y, -np.ones_like(x), np.ones_like(x)], axis=-1) @ inverse.T
    far = np.stack([x, y, np.ones_like(x), np.ones_like(x)], axis=-1) @ inverse.T
    near = near[..., :3] / near[..., 3:]
    directions = far[..., :3] / far[..., 3:] - near
    return near, directions / np.linalg.norm(directions, axis=-1, keepdims=True)
