"""The display transform sRGB(x / (1 + x)): R trains and every image metric compares in this space."""

from __future__ import annotations

import numpy as np
import torch


# Bounds of the display transform's inverse (a display value of 1 is infinite radiance).
DISPLAY_MAX = 1.0 - 1e-4


def srgb_oetf(linear):
    if isinstance(linear, np.ndarray):
        linear = np.clip(linear, 0.0, 1.0)
        return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
    linear = linear.clamp(0.0, 1.0)
    # the clamp inside the power keeps its gradient finite at 0
    return torch.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear.clamp(min=0.0031308) ** (1 / 2.4) - 0.055)


def srgb_eotf(encoded):
    if isinstance(encoded, np.ndarray):
        encoded = np.clip(encoded, 0.0, 1.0)
        return np.where(encoded <= 0.04045, encoded / 12.92, np.power((encoded + 0.055) / 1.055, 2.4))
    encoded = encoded.clamp(0.0, 1.0)
    return torch.where(encoded <= 0.04045, encoded / 12.92, ((encoded.clamp(min=0.04045) + 0.055) / 1.055) ** 2.4)


def display(linear):
    """Linear HDR radiance -> display image in [0, 1): sRGB(x / (1 + x)), x clamped at 0."""
    if isinstance(linear, np.ndarray):
        x = np.maximum(linear, 0.0)
    else:
        x = linear.clamp(min=0.0)
    return srgb_oetf(x / (1.0 + x))


def display_inverse(shown):
    """The inverse of ``display`` (display values are clamped below 1: radiance <= ~1e4)."""
    if isinstance(shown, np.ndarray):
        reinhard = srgb_eotf(np.clip(shown, 0.0, DISPLAY_MAX))
    else:
        reinhard = srgb_eotf(shown.clamp(0.0, DISPLAY_MAX))
    reinhard = reinhard.clip(0.0, DISPLAY_MAX) if isinstance(reinhard, np.ndarray) else reinhard.clamp(0.0, DISPLAY_MAX)
    return reinhard / (1.0 - reinhard)


