"""The R-buffer generator B in the GlassNet layout, with one head per method.

    opaque G-buffer -> [position encoding] -> encoder UNet -> features F
    for each glass layer i: per-layer net(cat(F, layer i)) * coverage_i, summed over i
    cat(F, sum) -> decoder UNet -> head

The sum makes B invariant to the order of the glass layers and lets it run with any
number of them (L >= 1). Heads:
- ``ssnrb``: 3 channels, world position normalised by the scene bounds (the paper's
  method: a world position, projected through Eq. 6 with each frame's camera). With
  ``base="opaque"`` (the default) the head predicts an *offset* that is added to the
  opaque G-buffer position at the same pixel, i.e. to the point the ray would reach if
  the glass did not bend it; a conv net is slow to learn the identity map an absolute
  position needs (bench/results/design_choices.md). The output is still the world
  position, so inference and metrics are unchanged. Linear, no tanh: surfaces often lie *on* the bounds (a floor at the box's bottom is exactly -1),
  where tanh would need an infinite pre-activation and its gradient vanishes.
- ``screen``: 2 channels, NDC; linear too, since refraction may land off-screen (|NDC| > 1).
- ``uv``: 2 channels UV then (num_objects + 1) object-index logits (index 0 = background).
- ``hybrid`` (beyond the paper, its future work): ssnrb's 3 world-position channels (same
  opaque-position base), then uv's 2 UV channels and (num_objects + 1) logits. Inference
  uses the screen lookup at Proj(position) where that point is visible and the object
  texture at the UV where it is off-screen or occluded (ml/refraction/fallback.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn

from ...errors import SsnrbError
from ...vocabulary import BASE_ONLY_SIZE, GENERATOR_BASES, GENERATOR_METHODS, SIZES as SIZE_NAMES
from ...formats.frames import (GLASS_AS_OBJECTS, GLASS_AS_STORED, GLASS_CHANNELS, OPAQUE_CHANNELS, OPAQUE_INPUT_LAYOUT,
                               layout_slice)
from ..refraction.prior import PRIOR_CHANNELS, PRIOR_NDC, PRIOR_POSITION
from .blocks import RBufferNetwork, UNet, check_glass_layers

METHODS = GENERATOR_METHODS
# methods whose first 3 head channels are a world position (with the ssnrb base)
POSITION_METHODS = ("ssnrb", "hybrid")
# methods whose lookup reads the opaque objects' own albedo textures (dataset object_textures/)
TEXTURE_METHODS = ("uv", "hybrid")
# ssnrb: the head predicts an offset added to this base, in normalised world coordinates.
# "opaque" = the opaque G-buffer position at the same pixel (where the ray lands when
# refraction is ignored); "analytic" = the image-space tracer's landing point
# (ml/refraction/prior.py; screen takes its NDC); "none" = the head predicts the position
# itself (the first version; kept to reproduce the ablation).
SSNRB_BASES = GENERATOR_BASES
# methods whose head may have a base: ssnrb and hybrid any of SSNRB_BASES, screen "analytic" (or none)
BASE_METHODS = ("ssnrb", "hybrid", "screen")
DEFAULT_SSNRB_BASE = "opaque"
# what training gives ssnrb, hybrid and screen unless told otherwise: the analytic prior, by measurement
# (bench/results/analytic_base.md); a config built in code keeps DEFAULT_SSNRB_BASE (no prior input needed)
DEFAULT_TRAINING_BASE = "analytic"
# name -> (base width, UNet levels). xs/s train in minutes on 2 CPU cores at 64x64;
# m is about CrystalNet's published width (base 32, 4 levels).
SIZES = dict(zip(SIZE_NAMES, ((8, 2), (16, 3), (32, 4), (64, 4))))


def output_channels(method: str, num_objects: int) -> int:
    if method == "ssnrb":
        return 3
    if method == "screen":
        return 2
    if method == "uv":
        return 2 + num_objects + 1
    if method == "hybrid":
        return 3 + 2 + num_objects + 1
    raise SsnrbError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


@dataclass
class GeneratorConfig:
    method: str
    width: int
    depth: int
    num_objects: int = 0
    opaque_channels: int = OPAQUE_CHANNELS
    glass_channels: int = GLASS_CHANNELS
    size: str | None = None
    bounds: dict | None = field(default=None)  # the scene box the ssnrb head is normalised by
    # ssnrb only: what the head's offset is added to (SSNRB_BASES). The dataclass default is
    # "none" so that a checkpoint config written before this field existed loads as the model
    # it was; new models come from for_size, which picks DEFAULT_SSNRB_BASE.
    base: str = "none"
    # "glassnet" (RBufferGenerator) or "crystalnet" (the peer, ml/models/peer.py). Configs written
    # before this field existed are GlassNet-layout models, hence the default.
    architecture: str = "glassnet"
    # the glass layers packed into depth peels before the per-layer net (blocks.glass_slots): what many
    # glass objects cost. Off unless asked (train's --glass-layers); configs written before it ran one pass per layer.
    glass_slots: bool = False

    @classmethod
    def for_size(cls, method: str, size: str, **kwargs) -> "GeneratorConfig":
        if size == BASE_ONLY_SIZE:
            kwargs.setdefault("base", DEFAULT_TRAINING_BASE)
            return cls(method=method, width=0, depth=0, size=size, **kwargs)
        if size not in SIZES:
            raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
        width, depth = SIZES[size]
        kwargs.setdefault("base", DEFAULT_SSNRB_BASE if method in POSITION_METHODS else "none")
        return cls(method=method, width=width, depth=depth, size=size, **kwargs)

    @property
    def reads_depth_peels(self) -> bool:
        """Whether B's output is the same on a frame's depth peels as on its per-object glass layers: it packs
        its glass itself (``glass_slots``), or it has no network (size none) and reads no glass layer."""
        return self.glass_slots or self.size == BASE_ONLY_SIZE

    @property
    def glass_as(self) -> str:
        """How this B's frames read a peel dataset's glass (RefractionFrames' ``glass_as``): the peels as stored
        where it reads depth peels, else a layer per object."""
        return GLASS_AS_STORED if self.reads_depth_peels else GLASS_AS_OBJECTS

    @property
    def prior_channels(self) -> int:
        """Channels of the analytic prior B receives beside the opaque G-buffer (0 without that base)."""
        return PRIOR_CHANNELS if self.base == "analytic" else 0

    def as_dict(self) -> dict:
        return asdict(self)


class RBufferGenerator(RBufferNetwork):
    """B in the GlassNet layout: encoder UNet, per-layer net summed over layers, decoder UNet, method head."""

    def __init__(self, config: GeneratorConfig):
        if config.method not in METHODS:
            raise SsnrbError(f"unknown method {config.method!r}; choose one of {', '.join(METHODS)}")
        if config.method in POSITION_METHODS and config.base not in SSNRB_BASES:
            raise SsnrbError(f"unknown ssnrb base {config.base!r}; choose one of {', '.join(SSNRB_BASES)}")
        if config.method not in POSITION_METHODS and config.base not in ("none", "analytic"):
            raise SsnrbError(f"a {config.method} head has no {config.base!r} base; use none or analytic")
        super().__init__(config, extra_opaque_channels=config.prior_channels)
        width = config.width
        self.encoder = UNet(self.opaque_in, width, config.depth)
        self.layer_net = nn.Sequential(
            nn.Conv2d(width + self.glass_in, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, width, 1))
        self.decoder = UNet(2 * width, width, config.depth)
        self.head = nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, output_channels(config.method, config.num_objects), 1))
        if config.base == "analytic" or (config.base == "opaque" and config.method in POSITION_METHODS):
            # start at the base exactly (the prior, or the point straight behind the glass): training adds
            # only what it gets wrong, whatever the random draw of the head; hybrid's UV and object rows keep it
            offset = self.head[-1]
            rows = 2 if config.method == "screen" else 3
            with torch.no_grad():
                offset.weight[:rows].zero_()
                offset.bias[:rows].zero_()

    def forward(self, opaque: torch.Tensor, glass: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """``prior``: ml/refraction/prior.prior_channels, required with the analytic base and ignored otherwise."""
        analytic = self.config.base == "analytic"
        if analytic and prior is None:
            raise SsnrbError("this B adds its offset to the analytic prior: pass prior (ml/refraction/prior.py)")
        features, summed = self.features_and_layer_sum(opaque, glass, prior.to(opaque.dtype) if analytic else None)
        output = self.head(self.decoder(torch.cat([features, summed], dim=1)))
        if analytic:
            base = prior[:, PRIOR_NDC if self.config.method == "screen" else PRIOR_POSITION].to(output.dtype)
            width = base.shape[1]
            output = torch.cat([output[:, :width] + base, output[:, width:]], dim=1)
        elif self.config.method in POSITION_METHODS and self.config.base == "opaque":
            # the input position is already normalised by the scene box (0 where no opaque surface:
            # the offset then starts from the box centre); hybrid's further channels get no base
            base = opaque[:, self.opaque_position].to(output.dtype)
            output = torch.cat([output[:, :3] + base, output[:, 3:]], dim=1)
        return output




# what a B with no network can be: its output is the base itself, so only heads that are all base
BASE_ONLY_BASES = {"ssnrb": ("analytic", "opaque"), "screen": ("analytic",)}


class BaseOnlyGenerator(RBufferNetwork):
    """B of size ``none``: no layers, the output is the base alone (the analytic prior's landing point, or with
    the opaque base the point straight behind the glass). It is what a trained B on that base outputs at step
    0, so everything that runs a B (metrics, ONNX, the preview) runs it, and a bake can ship it when training
    does not beat it."""

    def __init__(self, config: GeneratorConfig):
        nn.Module.__init__(self)  # GlassLayerNetwork would build encoders this model never runs
        bases = BASE_ONLY_BASES.get(config.method)
        if bases is None or config.base not in bases:
            raise SsnrbError(f"B of size {BASE_ONLY_SIZE!r} outputs its base alone: method ssnrb with the analytic "
                             f"or opaque base, or screen with the analytic base (got {config.method} with "
                             f"{config.base!r})")
        self.config = config
        self.opaque_position = layout_slice(OPAQUE_INPUT_LAYOUT, "position")

    def forward(self, opaque: torch.Tensor, glass: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        if self.config.base == "analytic":
            if prior is None:
                raise SsnrbError("this B is the analytic prior: pass prior (ml/refraction/prior.py)")
            base = prior[:, PRIOR_NDC if self.config.method == "screen" else PRIOR_POSITION]
        else:
            base = opaque[:, self.opaque_position]
        check_glass_layers(glass)
        # zeros shaped like every input (their values unread, so no inf reaches the sum): an exported file then
        # takes the same inputs as a trained B's
        keep_inputs = torch.zeros_like(opaque[:, :1]) + torch.zeros_like(glass[:, 0, :1]).to(opaque.dtype)
        return base.to(opaque.dtype) + keep_inputs
