"""Vector arithmetic over a last axis of 3, component by component, shared by the prior and its mesh path; and
over a first axis of 3 (``*_first``: (3, ...) arrays, whose loops run over the pixels), for the preview's shading.

numpy's reductions are slow on so short an axis, and a component-wise dot product makes no 3-wide
temporary; float32 in, float32 out.
"""

from __future__ import annotations

import numpy as np

_F32 = np.float32


def sum3(v):
    """Sum over a last axis of 3."""
    return v[..., 0] + v[..., 1] + v[..., 2]


def dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def cross(a, b):
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def normalise(v):
    return v / np.maximum(np.sqrt(sum3(v * v)), _F32(1e-12))[..., None]


def norm(v, axis=-1, keepdims=False):
    return np.sqrt((v * v).sum(axis, keepdims=keepdims))


def refract(direction, normal, eta):
    """Snell in vector form for rays (M, 3); ``normal`` faces the incoming ray, ``eta`` (M,) = n_in / n_out.
    -> (unit direction, total internal reflection (M,))."""
    cos_i = np.maximum(-dot(direction, normal), _F32(0.0))
    k = _F32(1.0) - eta * eta * (_F32(1.0) - cos_i * cos_i)
    tir = k < 0.0
    out = eta[:, None] * direction + (eta * cos_i - np.sqrt(np.maximum(k, _F32(0.0))))[:, None] * normal
    return normalise(out), tir


def reflect(direction, normal):
    return direction - _F32(2.0) * dot(direction, normal)[:, None] * normal


def dot_first(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def length_first(v):
    return np.sqrt(dot_first(v, v))


def normalised_first(v):
    return v / np.maximum(length_first(v), _F32(1e-12))
