"""Image metrics of the neural renderer, one implementation for tests, training, reports and benchmarks.

HDR and LDR. R predicts linear HDR radiance (a path-traced ``beauty`` is unbounded). Every
metric here except R.L1 compares *display images* in [0, 1]:

    display(x) = srgb_oetf(x / (1 + x)),   x = max(linear radiance, 0), per channel

(Reinhard's global operator, then the sRGB transfer curve), i.e. what a viewer sees. The
paper compares images in [0, 1]; this fixes how ours get there, once. The same transform
is R's training space (ml/train_renderer.py), so loss and metrics agree.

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
- ``r_l1``: the R-buffer metric of ml/metrics.py (not re-implemented here).

Arrays: torch tensors (3,H,W) / (B,3,H,W) or numpy (H,W,3); masks (H,W), (1,H,W) or
(B,1,H,W). Metrics compute in float64.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import SsnrbError

SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5
SSIM_K1, SSIM_K2 = 0.01, 0.03
# Bounds of the display transform's inverse (a display value of 1 is infinite radiance).
DISPLAY_MAX = 1.0 - 1e-4
METRIC_NAMES = ("l1", "ssim", "lpips", "dists", "flip", "t_l1", "t_ssim", "t_amp")


class ImageMetricError(SsnrbError, ValueError):
    """Input a metric cannot take (NaN, wrong shape ...): raised before any library sees it."""


# -- the display transform -------------------------------------------------------------------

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


# -- array plumbing ----------------------------------------------------------------------------

def as_batch(image, dtype=torch.float64) -> torch.Tensor:
    """(3,H,W)/(B,3,H,W) tensor or (H,W,3) numpy -> (B,C,H,W) tensor."""
    if isinstance(image, np.ndarray):
        if image.ndim != 3:
            raise ImageMetricError(f"expected an HxWxC image, got shape {image.shape}")
        image = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))
    if not isinstance(image, torch.Tensor):
        raise ImageMetricError(f"expected a tensor or numpy array, got {type(image).__name__}")
    if image.ndim == 3:
        image = image[None]
    if image.ndim != 4:
        raise ImageMetricError(f"expected (C,H,W) or (B,C,H,W), got shape {tuple(image.shape)}")
    return image.to(dtype)


def as_mask(mask, like: torch.Tensor) -> torch.Tensor:
    """(H,W), (1,H,W), (B,1,H,W) or numpy of those -> bool (B,1,H,W) matching ``like``."""
    if isinstance(mask, np.ndarray):
        mask = torch.from_numpy(np.ascontiguousarray(mask))
    mask = mask.to(like.device)
    while mask.ndim < 4:
        mask = mask[None]
    mask = mask > 0.5 if mask.dtype != torch.bool else mask
    if mask.shape[-2:] != like.shape[-2:]:
        raise ImageMetricError(f"mask is {tuple(mask.shape[-2:])}, image is {tuple(like.shape[-2:])}")
    return mask.expand(like.shape[0], 1, *like.shape[-2:])


def _pair(a, b) -> tuple[torch.Tensor, torch.Tensor]:
    a, b = as_batch(a), as_batch(b)
    if a.shape != b.shape:
        raise ImageMetricError(f"images differ in shape: {tuple(a.shape)} and {tuple(b.shape)}")
    return a, b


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


def gaussian_kernel(sigma: float = SSIM_SIGMA, truncate: float = SSIM_TRUNCATE, dtype=torch.float64) -> torch.Tensor:
    """scipy.ndimage's 1-D Gaussian: radius int(truncate * sigma + 0.5), normalised to sum 1."""
    radius = int(truncate * sigma + 0.5)
    x = torch.arange(-radius, radius + 1, dtype=dtype)
    weights = torch.exp(-0.5 * (x / sigma) ** 2)
    return weights / weights.sum()


def _symmetric_indices(length: int, radius: int, device) -> torch.Tensor:
    # scipy's 'reflect' (d c b a | a b c d | d c b a), for any radius
    index = torch.arange(-radius, length + radius, device=device) % (2 * length)
    return torch.where(index < length, index, 2 * length - 1 - index)


def gaussian_filter(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian of (B,C,H,W) with scipy-'reflect' borders (output the same size)."""
    radius = (kernel.numel() - 1) // 2
    channels = x.shape[1]
    kernel = kernel.to(device=x.device, dtype=x.dtype)
    x = x.index_select(-1, _symmetric_indices(x.shape[-1], radius, x.device))
    x = F.conv2d(x, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
    x = x.index_select(-2, _symmetric_indices(x.shape[-2], radius, x.device))
    return F.conv2d(x, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)


def ssim_map(a: torch.Tensor, b: torch.Tensor, data_range: float = 1.0, sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Per-pixel, per-channel SSIM (B,C,H,W) of (B,C,H,W) tensors; differentiable (used by R's loss)."""
    kernel = gaussian_kernel(sigma, dtype=a.dtype)
    if min(a.shape[-2:]) < kernel.numel():
        raise ImageMetricError(f"SSIM needs images of at least {kernel.numel()}x{kernel.numel()} pixels, "
                               f"got {tuple(a.shape[-2:])}")
    mu_a, mu_b = gaussian_filter(a, kernel), gaussian_filter(b, kernel)
    var_a = gaussian_filter(a * a, kernel) - mu_a * mu_a
    var_b = gaussian_filter(b * b, kernel) - mu_b * mu_b
    cov = gaussian_filter(a * b, kernel) - mu_a * mu_b
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))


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


# -- LPIPS and DISTS from weights on disk only ---------------------------------------------------

# The files looked for, by role; the first found wins. torchvision's backbone file names are
# those of its model zoo; the LPIPS linear layers are the lpips package's weights/v0.1/alex.pth,
# DISTS's alpha/beta the DISTS_pytorch package's weights.pt.
WEIGHT_FILES = {
    "alexnet": ("alexnet.safetensors", "alexnet-owt-7be5be79.pth", "alexnet.pth"),
    "lpips": ("lpips_alex.safetensors", "lpips_alex.pth", "alex.pth"),
    "vgg16": ("vgg16.safetensors", "vgg16-397923af.pth", "vgg16.pth"),
    "dists": ("dists.safetensors", "dists.pt", "weights.pt"),
}
WEIGHT_ENV = {"alexnet": "SSNRB_ALEXNET_WEIGHTS", "lpips": "SSNRB_LPIPS_WEIGHTS",
              "vgg16": "SSNRB_VGG16_WEIGHTS", "dists": "SSNRB_DISTS_WEIGHTS"}
WEIGHT_DIR_ENV = "SSNRB_METRIC_WEIGHTS"


def _torch_hub_checkpoints() -> Path:
    home = os.environ.get("TORCH_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME") or
                                                        os.path.expanduser("~/.cache"), "torch")
    return Path(home) / "hub" / "checkpoints"


def _package_dir(name: str) -> Path | None:
    import importlib.util

    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return Path(spec.origin).parent if spec is not None and spec.origin else None


def weight_search_places(role: str) -> list[Path]:
    """Every file path ``role`` is looked for at, in order (for the report's "looked in")."""
    places = []
    if os.environ.get(WEIGHT_ENV[role]):
        places.append(Path(os.environ[WEIGHT_ENV[role]]))
    folders = []
    if os.environ.get(WEIGHT_DIR_ENV):
        folders.append(Path(os.environ[WEIGHT_DIR_ENV]))
    folders.append(_torch_hub_checkpoints())
    package = {"lpips": ("lpips", "weights/v0.1"), "dists": ("DISTS_pytorch", "")}.get(role)
    if package is not None:
        found = _package_dir(package[0])
        if found is not None:
            folders.append(found / package[1])
    for folder in folders:
        places.extend(folder / name for name in WEIGHT_FILES[role])
    return places


def find_weights(role: str) -> tuple[Path | None, list[str]]:
    places = weight_search_places(role)
    for place in places:
        if place.is_file():
            return place, [str(p) for p in places]
    return None, [str(p) for p in places]


def describe_places(places: list[str]) -> str:
    """'a|b|c in /dir' per folder: the search list of find_weights, compactly."""
    folders: dict[str, list[str]] = {}
    for place in places:
        folders.setdefault(str(Path(place).parent), []).append(Path(place).name)
    return ", ".join(f"{'|'.join(names)} in {folder}" for folder, names in folders.items())


def load_weight_file(path: Path) -> dict[str, torch.Tensor]:
    """safetensors, or a torch .pth read with torch.load(weights_only=True) (tensors only, no code)."""
    if path.name.endswith(".safetensors"):
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unreadable file is reported, not raised
        raise SsnrbError(f"{path}: cannot read metric weights ({error})")
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise SsnrbError(f"{path}: expected a dict of tensors")
    return {k.removeprefix("module."): v for k, v in state.items() if isinstance(v, torch.Tensor)}


def alexnet_features() -> nn.Sequential:
    """torchvision's AlexNet ``features`` (indices match its state-dict keys)."""
    return nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
        nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2))


VGG16_LAYOUT = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


def vgg16_features() -> nn.Sequential:
    """torchvision's VGG16 ``features`` (indices match its state-dict keys)."""
    layers, previous = [], 3
    for entry in VGG16_LAYOUT:
        if entry == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(previous, entry, 3, padding=1), nn.ReLU()]
            previous = entry
    return nn.Sequential(*layers)


def _load_features(features: nn.Sequential, state: dict, path: Path) -> None:
    wanted = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
    try:
        features.load_state_dict(wanted)
    except RuntimeError as error:
        raise SsnrbError(f"{path}: not the expected backbone weights ({str(error)[:200]})")


class LPIPS(nn.Module):
    """LPIPS v0.1 with the AlexNet backbone (Zhang et al. 2018), inputs display images in [0, 1]."""

    CHANNELS = (64, 192, 384, 256, 256)
    SLICES = ((0, 2), (2, 5), (5, 8), (8, 10), (10, 12))

    def __init__(self):
        super().__init__()
        self.features = alexnet_features()
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in self.CHANNELS)
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

    def load(self, backbone: Path, linear: Path) -> "LPIPS":
        _load_features(self.features, load_weight_file(backbone), backbone)
        state = load_weight_file(linear)
        for i, lin in enumerate(self.lins):
            key = next((k for k in (f"lin{i}.model.1.weight", f"lin{i}.weight", f"lins.{i}.weight") if k in state), None)
            if key is None or state[key].shape != lin.weight.shape:
                raise SsnrbError(f"{linear}: no LPIPS linear layer {i} of shape {tuple(lin.weight.shape)}")
            lin.weight.data.copy_(state[key])
        return self.eval()

    def _taps(self, x):
        x = (x * 2 - 1 - self.shift) / self.scale
        taps = []
        for start, stop in self.SLICES:
            for index in range(start, stop):
                x = self.features[index](x)
            taps.append(x)
        return taps

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        total = 0.0
        for lin, fa, fb in zip(self.lins, self._taps(a), self._taps(b)):
            fa = fa / (fa.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            fb = fb / (fb.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            total = total + lin((fa - fb) ** 2).mean(dim=(2, 3))
        return total[:, 0]


class L2Pool(nn.Module):
    """DISTS's L2 pooling: sqrt(Hanning-weighted mean of x^2), stride 2."""

    def __init__(self, channels: int):
        super().__init__()
        window = torch.hann_window(5, periodic=False, dtype=torch.float32)[1:-1]
        kernel = window[:, None] * window[None, :]
        self.register_buffer("kernel", (kernel / kernel.sum())[None, None].repeat(channels, 1, 1, 1))
        self.channels = channels

    def forward(self, x):
        return (F.conv2d(x ** 2, self.kernel, stride=2, padding=1, groups=self.channels) + 1e-12).sqrt()


class DISTS(nn.Module):
    """DISTS (Ding et al. 2020) on a VGG16 backbone with L2 pooling; inputs display images in [0, 1]."""

    CHANNELS = (3, 64, 128, 256, 512, 512)
    # torchvision VGG16 feature indices of each stage (max-pools replaced by L2 pooling)
    STAGES = ((0, 4), (5, 9), (10, 16), (17, 23), (24, 30))

    def __init__(self):
        super().__init__()
        self.features = vgg16_features()
        self.pools = nn.ModuleList(L2Pool(c) for c in (64, 128, 256, 512))
        self.alpha = nn.Parameter(torch.zeros(1, sum(self.CHANNELS), 1, 1))
        self.beta = nn.Parameter(torch.zeros(1, sum(self.CHANNELS), 1, 1))
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def load(self, backbone: Path, alpha_beta: Path) -> "DISTS":
        _load_features(self.features, load_weight_file(backbone), backbone)
        state = load_weight_file(alpha_beta)
        for name in ("alpha", "beta"):
            if name not in state or state[name].numel() != sum(self.CHANNELS):
                raise SsnrbError(f"{alpha_beta}: no DISTS {name} of {sum(self.CHANNELS)} values")
            getattr(self, name).data.copy_(state[name].reshape(1, -1, 1, 1))
        return self.eval()

    def _taps(self, x):
        taps = [x]  # the first stage is the input image itself, not normalised (as DISTS)
        x = (x - self.mean) / self.std
        for stage, (start, stop) in enumerate(self.STAGES):
            if stage:
                x = self.pools[stage - 1](x)
            for index in range(start, stop):
                x = self.features[index](x)
            taps.append(x)
        return taps

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        total = self.alpha.sum() + self.beta.sum()
        alphas = torch.split(self.alpha / total, self.CHANNELS, dim=1)
        betas = torch.split(self.beta / total, self.CHANNELS, dim=1)
        structure, texture, c1, c2 = 0.0, 0.0, 1e-6, 1e-6
        for alpha, beta, fa, fb in zip(alphas, betas, self._taps(a), self._taps(b)):
            mean_a, mean_b = fa.mean((2, 3), keepdim=True), fb.mean((2, 3), keepdim=True)
            s1 = (2 * mean_a * mean_b + c1) / (mean_a ** 2 + mean_b ** 2 + c1)
            var_a = ((fa - mean_a) ** 2).mean((2, 3), keepdim=True)
            var_b = ((fb - mean_b) ** 2).mean((2, 3), keepdim=True)
            cov = (fa * fb).mean((2, 3), keepdim=True) - mean_a * mean_b
            s2 = (2 * cov + c2) / (var_a + var_b + c2)
            structure = structure + (alpha * s1).sum(1, keepdim=True)
            texture = texture + (beta * s2).sum(1, keepdim=True)
        return 1 - (structure + texture).flatten()


class PerceptualMetrics:
    """LPIPS and DISTS networks when their weights are on disk; ``status`` says why not otherwise."""

    def __init__(self, device: str | torch.device = "cpu"):
        self.models: dict[str, nn.Module | None] = {}
        self.status: dict[str, str] = {}
        for name, cls, backbone_role in (("lpips", LPIPS, "alexnet"), ("dists", DISTS, "vgg16")):
            backbone, backbone_places = find_weights(backbone_role)
            head, head_places = find_weights(name)
            if backbone is None or head is None:
                missing = [(role, places) for role, found, places in ((backbone_role, backbone, backbone_places),
                                                                     (name, head, head_places)) if found is None]
                self.models[name] = None
                self.status[name] = "n/a: weights not found on disk (nothing is downloaded); looked for " + "; ".join(
                    f"{role} as {describe_places(places)} (or set ${WEIGHT_ENV[role]})" for role, places in missing)
                continue
            try:
                self.models[name] = cls().load(backbone, head).to(device)
                self.status[name] = f"{backbone.name} + {head.name} from {head.parent}"
            except SsnrbError as error:
                self.models[name] = None
                self.status[name] = f"n/a: {error}"

    def __call__(self, name: str, reference: torch.Tensor, test: torch.Tensor) -> float | None:
        """Display images (3,H,W) or (B,3,H,W) in [0, 1] -> mean score, or None without weights."""
        model = self.models.get(name)
        if model is None:
            return None
        reference, test = _pair(reference, test)
        parameter = next(model.parameters())
        with torch.inference_mode():
            return float(model(reference.to(parameter), test.to(parameter)).mean())


# -- everything at once, for one frame ----------------------------------------------------------------

def frame_metrics(reference_linear, test_linear, glass_mask, perceptual: PerceptualMetrics | None = None) -> dict:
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
