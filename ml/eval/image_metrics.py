"""Image metrics of the neural renderer, one implementation for tests, training, reports and benchmarks.

HDR and LDR. R predicts linear HDR radiance (a path-traced ``beauty`` is unbounded). Every
metric here except R.L1 compares *display images* in [0, 1]:

    display(x) = srgb_oetf(x / (1 + x)),   x = max(linear radiance, 0), per channel

(Reinhard's global operator, then the sRGB transfer curve), i.e. what a viewer sees. The
paper compares images in [0, 1]; this fixes how ours get there, once. The same transform
is R's training space (ml/train/train_renderer.py), so loss and metrics agree.

- ``l1``: mean |a - b| over pixels and channels of the display images.
- ``ssim``: Wang et al. SSIM exactly as scikit-image's ``structural_similarity(a, b,
  gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1,
  channel_axis=-1)``: 11-tap Gaussian window (truncate 3.5), half-sample symmetric
  ('reflect') borders, K1 = 0.01, K2 = 0.03, mean of the SSIM map with the 5-pixel
  border cropped, averaged over channels. Tests check the agreement within 1e-3.
- ``t_l1``, ``t_ssim``: the same restricted to the *refractive area* M (pixels where a
  glass layer covers the pixel: ``glass_mask``, coverage > 0.5): mean |a - b| over M, and
  the mean over M of a masked SSIM map whose local means, variances and covariance are
  Gaussian-weighted over the pixels of M only (normalised convolution; no border crop).
  Pixels outside M change none of the three; with M = everything, t_ssim is the
  uncropped SSIM map's mean.
- ``t_amp``: L2 distance of the amplitude spectra on M. Per channel c,
  A_c(x) = |FFT2(x_c * M)| with the orthonormal FFT (norm="ortho"); then
  t_amp = sqrt(sum_c sum_uv (A_c(a) - A_c(b))^2 / (C * |M|)), an RMS over the masked
  pixels. By Parseval and the triangle inequality it lies in [0, RMS error on M].
- ``flip``: mean NVIDIA FLIP (``flip_evaluator``, LDR mode, sRGB input) of the display
  images. flip_evaluator *exits the process* on bad input, so ``flip`` first checks:
  finite, float, HxWx3, same shape, values in [0, 1]; it raises ImageMetricError.
- ``lpips`` (AlexNet, v0.1) and ``dists`` (VGG16): only from weights already on disk,
  never downloaded. ``find_perceptual_weights()`` says where it looked; absent weights
  give None, which reports print as "n/a (... looked in ...)".
- ``r_l1``: the R-buffer metric of ml/eval/rbuffer_metrics.py (not re-implemented here).

Arrays: torch tensors (3,H,W) / (B,3,H,W) or numpy (H,W,3); masks (H,W), (1,H,W) or
(B,1,H,W). Metrics compute in float64.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..image.arrays import _pair, as_mask
from ..image.display import display
from ..image.ssim import SSIM_K1, SSIM_K2, SSIM_SIGMA, ImageMetricError, gaussian_filter, gaussian_kernel, ssim_map

METRIC_NAMES = ("l1", "ssim", "lpips", "dists", "flip", "t_l1", "t_ssim", "t_amp")









# -- L1 and SSIM -----------------------------------------------------------------------------

def l1(a, b) -> float:
    a, b = _pair(a, b)
    return float((a - b).abs().mean())


def masked_l1(a, b, mask) -> float | None:
    """Mean |a - b| over masked pixels and channels; None for an empty mask."""
    a, b = _pair(a, b)
    m = as_mask(mask, a).to(a.dtype)
    count = float(m.sum()) * a.shape[1]
    return float(((a - b).abs() * m).sum()) / count if count else None


def ssim(a, b, data_range: float = 1.0) -> float:
    """Mean SSIM as scikit-image computes it (border of (win - 1) / 2 pixels cropped; channel mean)."""
    a, b = _pair(a, b)
    pad = (gaussian_kernel().numel() - 1) // 2
    return float(ssim_map(a, b, data_range)[..., pad:-pad, pad:-pad].mean())


def masked_ssim_map(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor, data_range: float = 1.0,
                    sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """SSIM map whose local statistics use masked pixels only (normalised convolution).

    Each window's Gaussian weights are restricted to the mask and renormalised, so pixels
    outside the mask do not influence any value; with a full mask this is ``ssim_map``.
    """
    kernel = gaussian_kernel(sigma, dtype=a.dtype)
    m = mask.to(a.dtype).expand_as(a)
    weight = gaussian_filter(m, kernel).clamp(min=1e-12)

    def local_mean(x):
        return gaussian_filter(x * m, kernel) / weight

    mu_a, mu_b = local_mean(a), local_mean(b)
    var_a = local_mean(a * a) - mu_a * mu_a
    var_b = local_mean(b * b) - mu_b * mu_b
    cov = local_mean(a * b) - mu_a * mu_b
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))


def masked_ssim(a, b, mask, data_range: float = 1.0) -> float | None:
    """T.SSIM: mean over masked pixels of ``masked_ssim_map`` (no border crop); None for an empty mask."""
    a, b = _pair(a, b)
    m = as_mask(mask, a)
    count = float(m.sum()) * a.shape[1]
    if not count:
        return None
    return float((masked_ssim_map(a, b, m, data_range) * m.to(a.dtype)).sum()) / count


def amplitude_spectrum_l2(a, b, mask) -> float | None:
    """T.Amp: RMS over the masked pixels of | |FFT(a M)| - |FFT(b M)| | (orthonormal FFT); None if empty."""
    a, b = _pair(a, b)
    m = as_mask(mask, a).to(a.dtype)
    count = float(m.sum()) * a.shape[1]
    if not count:
        return None
    spectrum_a = torch.fft.fft2(a * m, norm="ortho").abs()
    spectrum_b = torch.fft.fft2(b * m, norm="ortho").abs()
    return math.sqrt(float(((spectrum_a - spectrum_b) ** 2).sum()) / count)


# -- FLIP ------------------------------------------------------------------------------------

def check_flip_inputs(reference, test) -> tuple[np.ndarray, np.ndarray]:
    """-> the two images as contiguous float32 HxWx3 in [0, 1]; ImageMetricError otherwise."""
    checked = []
    for name, image in (("reference", reference), ("test", test)):
        if isinstance(image, torch.Tensor):
            raise ImageMetricError(f"FLIP {name}: expected a numpy HxWx3 array, got a torch tensor")
        if not isinstance(image, np.ndarray):
            raise ImageMetricError(f"FLIP {name}: expected a numpy HxWx3 array, got {type(image).__name__}")
        if not np.issubdtype(image.dtype, np.floating):
            raise ImageMetricError(f"FLIP {name}: expected floating-point values, got dtype {image.dtype}")
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
            raise ImageMetricError(f"FLIP {name}: expected an HxWx3 image, got shape {image.shape}")
        if not np.isfinite(image).all():
            raise ImageMetricError(f"FLIP {name}: {int((~np.isfinite(image)).sum())} values are NaN or infinite")
        if image.min() < 0.0 or image.max() > 1.0:
            raise ImageMetricError(f"FLIP {name}: LDR values must lie in [0, 1], got [{image.min():.4g}, "
                                   f"{image.max():.4g}] (pass display images)")
        checked.append(np.ascontiguousarray(image, dtype=np.float32))
    if checked[0].shape != checked[1].shape:
        raise ImageMetricError(f"FLIP: reference {checked[0].shape} and test {checked[1].shape} differ in shape")
    return checked[0], checked[1]


def flip(reference, test) -> float:
    """Mean LDR-FLIP of two display images (numpy HxWx3 in [0, 1], sRGB-encoded)."""
    reference, test = check_flip_inputs(reference, test)
    import flip_evaluator

    _, mean, _ = flip_evaluator.evaluate(reference, test, "LDR", inputsRGB=True, applyMagma=False)
    return float(mean)


def flip_map(reference, test) -> np.ndarray:
    reference, test = check_flip_inputs(reference, test)
    import flip_evaluator

    error, _, _ = flip_evaluator.evaluate(reference, test, "LDR", inputsRGB=True, applyMagma=False)
    return np.asarray(error)[..., 0]


# -- everything at once, for one frame ----------------------------------------------------------------

def frame_metrics(reference_linear, test_linear, glass_mask, perceptual=None) -> dict:
    """All image metrics of one frame: linear HDR (3,H,W) tensors, glass mask (1,H,W) -> {name: float | None}.

    Non-finite radiance is an error (ImageMetricError), never a silent NaN in a table.
    """
    reference, test = _pair(reference_linear, test_linear)
    for name, image in (("reference", reference), ("test", test)):
        if not torch.isfinite(image).all():
            raise ImageMetricError(f"{name} image holds {int((~torch.isfinite(image)).sum())} NaN/inf values")
    a, b = display(reference), display(test)
    values = {
        "l1": l1(a, b), "ssim": ssim(a, b),
        "flip": flip(a[0].permute(1, 2, 0).numpy(), b[0].permute(1, 2, 0).numpy()),
        "t_l1": masked_l1(a, b, glass_mask), "t_ssim": masked_ssim(a, b, glass_mask),
        "t_amp": amplitude_spectrum_l2(a, b, glass_mask),
    }
    for name in ("lpips", "dists"):
        values[name] = perceptual(name, a.float(), b.float()) if perceptual is not None else None
    return values
