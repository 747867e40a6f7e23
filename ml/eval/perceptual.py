"""LPIPS (AlexNet) and DISTS (VGG16) from weights already on disk, never downloaded; where it looked when absent."""

from __future__ import annotations

import os
from pathlib import Path
import torch
import torch.nn as nn
import torch.nn.functional as F
from ...errors import SsnrbError
from ..image.arrays import _pair

VGG16_LAYOUT = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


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


