"""W2S projection in numpy (float32, channels first): clip = P @ V @ [p, 1], NDC x right and y up.

The conventions and limits of ml/refraction/projection.py (its differentiable torch form, used
by the losses); here for the analytic prior (analytic_prior.py) and the Blender side's R-buffer
(ssnrb_addon/numpy_rbuffer.py).
"""

from __future__ import annotations

import numpy as np

# the same limits as ml/refraction/projection.py
MIN_CLIP_W = 1e-4
NDC_LIMIT = 4.0


def clip_coordinates(points_world: np.ndarray, view: np.ndarray, projection: np.ndarray) -> np.ndarray:
    """(3,H,W) world points -> (4,H,W) clip coordinates, in float32 as the torch version."""
    matrix = np.asarray(projection, np.float32) @ np.asarray(view, np.float32)
    points = np.asarray(points_world, np.float32)
    return np.einsum("ij,jhw->ihw", matrix[:, :3], points) + matrix[:, 3, None, None]


def project_to_ndc(points_world: np.ndarray, view: np.ndarray, projection: np.ndarray):
    """(3,H,W) world points -> (NDC (2,H,W), in_frustum (1,H,W) bool); behind the camera is clamped, flagged."""
    clip = clip_coordinates(points_world, view, projection)
    w = clip[3:4]
    ndc = np.clip(clip[:2] / np.maximum(w, np.float32(MIN_CLIP_W)), -NDC_LIMIT, NDC_LIMIT)
    in_frustum = (w > MIN_CLIP_W) & (np.abs(ndc) <= 1.0).all(axis=0, keepdims=True)
    return ndc, in_frustum
