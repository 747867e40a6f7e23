"""The neural renderer R in the GlassNet layout (paper §3.4), sharing B's building blocks.

    opaque G-buffer [+ direct light] -> [position encoding] -> encoder UNet -> features F
    for each glass layer i: per-layer net(cat(F, layer i)) * coverage_i, summed over i
    cat(F, sum, R-buffer texture, glass mask) -> decoder UNet
    cat(decoder, R-buffer texture) -> head -> image

The head's form (``head``):

- ``factored`` (the default, by measurement: bench/results/renderer_head.md): texture detail
  comes from the buffers, not from the weights. The head predicts a shading multiplier M
  and an added term A (3 channels each, softplus), and the linear image is
  ``base * M + A`` with base = the opaque albedo outside the glass and the R-buffer
  texture (the refracted albedo) inside it (glassnet: zero inside, as it has no R-buffer).
  The albedo is the screen texture under the beauty's pixel filter (ml/image/pixel_filter.py;
  the ``albedo`` input), not the point-sampled G-buffer albedo, whose texture edges the
  shading would otherwise have to carry.
  M carries lighting and shadows (and, in the glass, transmittance and the light at the
  refracted point), A what no texture explains: background, reflections, highlights;
- ``direct``: the head predicts the display image through a sigmoid (the first version,
  kept as the ablation and for runs saved before ``head`` existed).

Inputs are B's (formats/frames.generator_inputs: positions normalised by the scene bounds,
normals, albedo, roughness, coverage, view direction, glass layers with IOR), plus:

- the **R-buffer texture** (3 channels) for ``ssnrb``, ``screen`` and ``uv``; the
  ``glassnet`` baseline is the same network without it (``rbuffer_channels = 0``). It
  enters the decoder and, again, the head, so the refracted texture's high frequencies
  have a short path to the output;
- **direct lighting** (the exported Diffuse Direct pass) when ``use_direct`` is set, as
  ``train-renderer`` does by default: EEVEE's pass does not equal Cycles' pixel for pixel, but
  fed in its place at test time R scores the same (bench/results/renderer_head.md).

The loss compares display images (ml/image/display.py: sRGB of x/(1+x)); ``forward``
returns linear HDR radiance (through the display transform's inverse, bounded at ~1e4).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...errors import SsnrbError
from ...vocabulary import RENDERER_HEADS, RENDERER_METHODS
from ...formats.frames import GLASS_CHANNELS, OPAQUE_CHANNELS
from ..image.display import display, display_inverse
from .blocks import GlassLayerNetwork, UNet
from .generator import SIZES

RBUFFER_CHANNELS = 3
DIRECT_CHANNELS = 3
DEFAULT_HEAD = "factored"
# the factored head starts at image = base * 1 + 0.01: the textures as they are, a faint added term
_START_MULTIPLIER, _START_ADDED = 1.0, 0.01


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
    # RENDERER_HEADS; the dataclass default is what runs saved before this field were, for_size picks DEFAULT_HEAD
    head: str = "direct"

    @classmethod
    def for_size(cls, method: str, size: str, **kwargs) -> "RendererConfig":
        if method not in RENDERER_METHODS:
            raise SsnrbError(f"unknown renderer method {method!r}; choose one of {', '.join(RENDERER_METHODS)}")
        if size not in SIZES:
            raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
        width, depth = SIZES[size]
        kwargs.setdefault("rbuffer_channels", 0 if method == "glassnet" else RBUFFER_CHANNELS)
        kwargs.setdefault("head", DEFAULT_HEAD)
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
        if config.head not in RENDERER_HEADS:
            raise SsnrbError(f"unknown renderer head {config.head!r}; choose one of {', '.join(RENDERER_HEADS)}")
        super().__init__(config, extra_opaque_channels=DIRECT_CHANNELS if config.use_direct else 0)
        width, opaque_in, glass_in = config.width, self.opaque_in, self.glass_in
        rbuffer = config.rbuffer_channels
        self.encoder = UNet(opaque_in, width, config.depth)
        self.layer_net = nn.Sequential(
            nn.Conv2d(width + glass_in, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, width, 1))
        self.decoder = UNet(2 * width + rbuffer + 1, width, config.depth)
        factored = config.head == "factored"
        self.head = nn.Sequential(nn.Conv2d(width + rbuffer, width, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, 6 if factored else 3, 1))
        if factored:
            with torch.no_grad():
                self.head[-1].bias[:3].fill_(_softplus_inverse(_START_MULTIPLIER))
                self.head[-1].bias[3:].fill_(_softplus_inverse(_START_ADDED))

    def display_image(self, opaque: torch.Tensor, glass: torch.Tensor, glass_mask: torch.Tensor,
                      rbuffer: torch.Tensor | None = None, direct: torch.Tensor | None = None,
                      albedo: torch.Tensor | None = None) -> torch.Tensor:
        """The prediction in display space (B,3,H,W), values in (0, 1): what the loss sees.

        ``albedo`` (B,3,H,W): the factored head's filtered albedo (ml/image/pixel_filter.filtered_albedo).
        """
        config = self.config
        if config.rbuffer_channels and rbuffer is None:
            raise SsnrbError(f"the {config.method} renderer needs the R-buffer texture as input")
        if config.use_direct and direct is None:
            raise SsnrbError("this renderer was trained with direct lighting; pass the dataset's direct pass")
        if config.head == "factored" and albedo is None:
            raise SsnrbError("the factored renderer multiplies the filtered albedo: pass albedo "
                             "(ml/image/pixel_filter.filtered_albedo of the frame's screen texture)")
        raw = self._head_output(opaque, glass, glass_mask, rbuffer, direct)
        if config.head == "direct":
            return torch.sigmoid(raw)
        multiplier, added = _shading(raw)
        return compose(multiplier, added, self.factored_base(glass_mask, albedo, rbuffer))

    def _head_output(self, opaque, glass, glass_mask, rbuffer, direct) -> torch.Tensor:
        config = self.config
        features, summed = self.features_and_layer_sum(opaque, glass, direct if config.use_direct else None)
        extra = [rbuffer] if config.rbuffer_channels else []
        decoded = self.decoder(torch.cat([features, summed, *extra, glass_mask], dim=1))
        return self.head(torch.cat([decoded, *extra], dim=1)).float()

    def shading(self, opaque, glass, glass_mask, rbuffer=None, direct=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The factored head's multiplier M and added term A (B,3,H,W each, linear, >= 0): the smooth part of the
        image, which may be computed at a lower resolution and upsampled (ml/models/inference.renderer_image_at)."""
        if self.config.head != "factored":
            raise SsnrbError("only the factored renderer separates shading from texture")
        return _shading(self._head_output(opaque, glass, glass_mask, rbuffer, direct))

    def factored_base(self, glass_mask, albedo, rbuffer=None) -> torch.Tensor:
        """What M multiplies: the filtered albedo outside the glass, the R-buffer texture inside (glassnet: 0)."""
        inside = glass_mask.float()
        base = albedo.float() * (1.0 - inside)
        if self.config.rbuffer_channels:
            base = base + rbuffer.float() * inside
        return base

    def forward(self, opaque, glass, glass_mask, rbuffer=None, direct=None, albedo=None) -> torch.Tensor:
        """Linear HDR radiance (B,3,H,W), >= 0."""
        return display_inverse(self.display_image(opaque, glass, glass_mask, rbuffer, direct, albedo))


def _shading(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return F.softplus(raw[:, :3]), F.softplus(raw[:, 3:])


def compose(multiplier: torch.Tensor, added: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """The factored head's display image: display(base * M + A)."""
    return display(base * multiplier + added)


def _softplus_inverse(value: float) -> float:
    return math.log(math.expm1(value))


def build_renderer(config: RendererConfig) -> NeuralRenderer:
    return NeuralRenderer(config)


# -- what feeds R, shared by training, evaluation and the preview ---------------------------------

def renderer_loss(display_prediction: torch.Tensor, beauty: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """L1 + DSSIM in display space, DSSIM = (1 - SSIM) / 2: (total, parts as floats).

    This is CrystalNet's 2 L1 + (1 - SSIM) halved. SSIM is ml/image/ssim.ssim_map (the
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
    from ..image.pixel_filter import filtered_albedo

    arguments = {"opaque": batch["opaque"], "glass": batch["glass"], "glass_mask": batch["glass_mask"]}
    if config.rbuffer_channels:
        if rbuffer is None:
            raise SsnrbError(f"the {config.method} renderer needs an R-buffer texture")
        arguments["rbuffer"] = rbuffer
    if config.use_direct:
        if batch.get("direct") is None:
            raise SsnrbError("this renderer uses direct lighting, which the dataset lacks")
        arguments["direct"] = batch["direct"]
    if config.head == "factored":
        arguments["albedo"] = filtered_albedo(batch)
    return arguments


def renderer_display_at(model: NeuralRenderer, batch: dict, rbuffer: torch.Tensor | None, factor: int = 1
                        ) -> torch.Tensor:
    """R's display image at full resolution, its shading computed on every ``factor``-th pixel and upsampled
    guided by the full-resolution G-buffers (ml/refraction/upsample.py); the albedo and R-buffer texture it
    multiplies stay at full resolution, so texture detail does not depend on the factor. Factored head only
    for factor > 1."""
    from ..refraction.upsample import frame_guide, guided_upsample, point_sampled

    arguments = renderer_arguments(model.config, batch, rbuffer)
    if factor == 1:
        return model.display_image(**arguments)
    if model.config.head != "factored":
        raise SsnrbError("a lower internal resolution needs the factored renderer (its shading is what is upsampled)")
    low = point_sampled(batch, factor)
    start = factor // 2
    low_rbuffer = rbuffer[..., start::factor, start::factor] if rbuffer is not None else None
    multiplier, added = model.shading(low["opaque"], low["glass"], low["glass_mask"], low_rbuffer,
                                      low.get("direct") if model.config.use_direct else None)
    shading = guided_upsample(torch.cat([multiplier, added], dim=1), frame_guide(batch["opaque"], batch["glass"]),
                              factor)
    return compose(shading[:, :3], shading[:, 3:], model.factored_base(batch["glass_mask"], arguments["albedo"],
                                                                        rbuffer))
