"""The neural renderer R in the GlassNet layout (paper §3.4), sharing B's building blocks.

    opaque G-buffer [+ direct light] -> [position encoding] -> encoder UNet -> features F
    for each glass layer i: per-layer net(cat(F, layer i)) * coverage_i, summed over i
    cat(F, sum, R-buffer texture, glass mask) -> decoder UNet
    cat(decoder, R-buffer texture) -> head -> display image -> linear HDR radiance

Inputs are B's (ml/dataset.generator_inputs: positions normalised by the scene bounds,
normals, albedo, roughness, coverage, view direction, glass layers with IOR), plus:

- the **R-buffer texture** (3 channels) for ``ssnrb``, ``screen`` and ``uv``; the
  ``glassnet`` baseline is the same network without it (``rbuffer_channels = 0``). It
  enters the decoder and, again, the head, so the refracted texture's high frequencies
  have a short path to the output;
- **direct lighting** only when ``use_direct`` is set and the dataset has it. Off by
  default: the Blender preview rasterises with EEVEE, whose direct light does not match
  the Cycles pass R would be trained on.

The head predicts the image in display space (ml/image_metrics.display: sRGB of x/(1+x))
through a sigmoid, which is also the space of the loss; ``forward`` returns linear HDR
radiance, its inverse (bounded at ~1e4).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn

from ...errors import SsnrbError
from ...vocabulary import RENDERER_METHODS
from ...formats.frames import GLASS_CHANNELS, OPAQUE_CHANNELS
from ..image.display import display_inverse
from .blocks import GlassLayerNetwork, UNet
from .generator import SIZES

RBUFFER_CHANNELS = 3
DIRECT_CHANNELS = 3


@dataclass
class RendererConfig:
    method: str
    width: int
    depth: int
    size: str | None = None
    use_direct: bool = False
    rbuffer_channels: int = RBUFFER_CHANNELS
    opaque_channels: int = OPAQUE_CHANNELS
    glass_channels: int = GLASS_CHANNELS
    bounds: dict | None = field(default=None)  # the scene box its position inputs were normalised by
    generator: dict | None = field(default=None)  # the B run its R-buffers came from (None for glassnet)
    rbuffer_source: str | None = None  # "truth" or "predicted" (what it was trained on)

    @classmethod
    def for_size(cls, method: str, size: str, **kwargs) -> "RendererConfig":
        if method not in RENDERER_METHODS:
            raise SsnrbError(f"unknown renderer method {method!r}; choose one of {', '.join(RENDERER_METHODS)}")
        if size not in SIZES:
            raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
        width, depth = SIZES[size]
        kwargs.setdefault("rbuffer_channels", 0 if method == "glassnet" else RBUFFER_CHANNELS)
        return cls(method=method, width=width, depth=depth, size=size, **kwargs)

    def as_dict(self) -> dict:
        return asdict(self)


class NeuralRenderer(GlassLayerNetwork):
    """R: (opaque, glass, glass_mask[, rbuffer][, direct]) -> linear HDR RGB (B,3,H,W)."""

    checkpoint_kind = "renderer"

    def __init__(self, config: RendererConfig):
        if config.method not in RENDERER_METHODS:
            raise SsnrbError(f"unknown renderer method {config.method!r}; choose one of {', '.join(RENDERER_METHODS)}")
        if (config.method == "glassnet") != (config.rbuffer_channels == 0):
            raise SsnrbError(f"{config.method}: glassnet and only glassnet runs without an R-buffer input "
                             f"(got {config.rbuffer_channels} R-buffer channels)")
        super().__init__(config, extra_opaque_channels=DIRECT_CHANNELS if config.use_direct else 0)
        width, opaque_in, glass_in = config.width, self.opaque_in, self.glass_in
        rbuffer = config.rbuffer_channels
        self.encoder = UNet(opaque_in, width, config.depth)
        self.layer_net = nn.Sequential(
            nn.Conv2d(width + glass_in, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, width, 1))
        self.decoder = UNet(2 * width + rbuffer + 1, width, config.depth)
        self.head = nn.Sequential(nn.Conv2d(width + rbuffer, width, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, 3, 1))

    def display_image(self, opaque: torch.Tensor, glass: torch.Tensor, glass_mask: torch.Tensor,
                      rbuffer: torch.Tensor | None = None, direct: torch.Tensor | None = None) -> torch.Tensor:
        """The prediction in display space (B,3,H,W), values in (0, 1): what the loss sees."""
        config = self.config
        if config.rbuffer_channels and rbuffer is None:
            raise SsnrbError(f"the {config.method} renderer needs the R-buffer texture as input")
        if config.use_direct and direct is None:
            raise SsnrbError("this renderer was trained with direct lighting; pass the dataset's direct pass")
        features, summed = self.features_and_layer_sum(opaque, glass, direct if config.use_direct else None)
        extra = [rbuffer] if config.rbuffer_channels else []
        decoded = self.decoder(torch.cat([features, summed, *extra, glass_mask], dim=1))
        return torch.sigmoid(self.head(torch.cat([decoded, *extra], dim=1)).float())

    def forward(self, opaque, glass, glass_mask, rbuffer=None, direct=None) -> torch.Tensor:
        """Linear HDR radiance (B,3,H,W), >= 0."""
        return display_inverse(self.display_image(opaque, glass, glass_mask, rbuffer, direct))


def build_renderer(config: RendererConfig) -> NeuralRenderer:
    return NeuralRenderer(config)


# -- what feeds R, shared by training, evaluation and the preview ---------------------------------

def renderer_loss(display_prediction: torch.Tensor, beauty: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """L1 + DSSIM in display space, DSSIM = (1 - SSIM) / 2: (total, parts as floats).

    This is CrystalNet's 2 L1 + (1 - SSIM) halved. SSIM is ml/image_metrics.ssim_map (the
    metric's own window), averaged over the whole map.
    """
    from ..image.display import display
    from ..image.ssim import ssim_map

    target = display(beauty.float())
    prediction = display_prediction.float()
    l1 = (prediction - target).abs().mean()
    dssim = (1.0 - ssim_map(prediction, target).mean()) / 2.0
    total = l1 + dssim
    return total, {"l1": float(l1.detach()), "dssim": float(dssim.detach())}


def renderer_arguments(config: RendererConfig, batch: dict, rbuffer: torch.Tensor | None) -> dict:
    """Keyword arguments of NeuralRenderer from a RefractionFrames-style batch (+ 'direct')."""
    arguments = {"opaque": batch["opaque"], "glass": batch["glass"], "glass_mask": batch["glass_mask"]}
    if config.rbuffer_channels:
        if rbuffer is None:
            raise SsnrbError(f"the {config.method} renderer needs an R-buffer texture")
        arguments["rbuffer"] = rbuffer
    if config.use_direct:
        if batch.get("direct") is None:
            raise SsnrbError("this renderer uses direct lighting, which the dataset lacks")
        arguments["direct"] = batch["direct"]
    return arguments
