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
  the glass did not bend it. Without it B must rebuild an absolute position from
  scratch, and a conv net is slow to learn that identity map: on the test scene (80
  train frames at 32x32, size s, 1500 steps, world L1 loss, seed 0) its test-frame L1
  against the ray-traced albedo was 0.169, no better than ignoring refraction
  (identity, 0.172); the offset form reached 0.078 with the same loss, and 0.060 (mean
  of two seeds) with the NDC-weighted loss of losses.py, where direct NDC prediction
  (screen) gets 0.070. The output is still the world position, so inference and
  metrics are unchanged. Linear, no
  tanh: surfaces often lie *on* the bounds (a floor at the box's bottom is exactly -1),
  where tanh would need an infinite pre-activation and its gradient vanishes.
- ``screen``: 2 channels, NDC; linear too, since refraction may land off-screen (|NDC| > 1).
- ``uv``: 2 channels UV then (num_objects + 1) object-index logits (index 0 = background).
- ``hybrid`` (beyond the paper, its future work): ssnrb's 3 world-position channels (same
  opaque-position base), then uv's 2 UV channels and (num_objects + 1) logits. Inference
  uses the screen lookup at Proj(position) where that point is visible and the object
  texture at the UV where it is off-screen or occluded (ml/fallback.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import SsnrbError
from .dataset import GLASS_CHANNELS, GLASS_INPUT_LAYOUT, OPAQUE_CHANNELS, OPAQUE_INPUT_LAYOUT, layout_slice

METHODS = ("ssnrb", "screen", "uv", "hybrid")
# methods whose first 3 head channels are a world position (with the ssnrb base)
POSITION_METHODS = ("ssnrb", "hybrid")
# methods whose lookup reads the opaque objects' own albedo textures (dataset object_textures/)
TEXTURE_METHODS = ("uv", "hybrid")
# ssnrb: the head predicts an offset added to this base, in normalised world coordinates.
# "opaque" = the opaque G-buffer position at the same pixel (where the ray lands when
# refraction is ignored); "none" = the head predicts the position itself (the first
# version; kept to reproduce the ablation).
SSNRB_BASES = ("none", "opaque")
DEFAULT_SSNRB_BASE = "opaque"
# name -> (base width, UNet levels). xs/s train in minutes on 2 CPU cores at 64x64;
# m is about CrystalNet's published width (base 32, 4 levels).
SIZES = {"xs": (8, 2), "s": (16, 3), "m": (32, 4), "l": (64, 4)}
POSITION_ENCODING_CHANNELS = 16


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
    # "glassnet" (RBufferGenerator) or "crystalnet" (the peer, ml/peer.py). Configs written
    # before this field existed are GlassNet-layout models, hence the default.
    architecture: str = "glassnet"

    @classmethod
    def for_size(cls, method: str, size: str, **kwargs) -> "GeneratorConfig":
        if size not in SIZES:
            raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
        width, depth = SIZES[size]
        kwargs.setdefault("base", DEFAULT_SSNRB_BASE if method in POSITION_METHODS else "none")
        return cls(method=method, width=width, depth=depth, size=size, **kwargs)

    def as_dict(self) -> dict:
        return asdict(self)


def encode_positions(x: torch.Tensor, slices, encoding: nn.Module) -> torch.Tensor:
    """x with its position channels (``slices``) replaced by their learned encoding, put first."""
    encoded = [encoding(x[:, s]) for s in slices]
    keep = torch.ones(x.shape[1], dtype=torch.bool, device=x.device)
    for s in slices:
        keep[s] = False
    return torch.cat(encoded + [x[:, keep]], dim=1)


def check_glass_layers(glass: torch.Tensor) -> None:
    if glass.ndim != 5 or glass.shape[1] < 1:
        raise SsnrbError(f"glass layers must be (batch, layers >= 1, channels, H, W), got {tuple(glass.shape)}")


def summed_over_layers(features: torch.Tensor, glass: torch.Tensor, layer_net: nn.Module, position_slices,
                       position_encoding: nn.Module, coverage: slice) -> torch.Tensor:
    """layer_net(cat(F, layer i)) * coverage_i summed over the glass layers: order-free, any count."""
    check_glass_layers(glass)
    batch, layers, channels, height, width = glass.shape
    flat = glass.reshape(batch * layers, channels, height, width)
    flat_in = encode_positions(flat, position_slices, position_encoding)
    repeated = features[:, None].expand(-1, layers, -1, -1, -1).reshape(batch * layers, -1, height, width)
    per_layer = layer_net(torch.cat([repeated, flat_in], dim=1)) * flat[:, coverage]
    return per_layer.reshape(batch, layers, -1, height, width).sum(dim=1)


def conv_block(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.ReLU(inplace=True),
                         nn.Conv2d(out_channels, out_channels, 3, padding=1), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """``depth`` levels of width w, 2w, 4w ...; bilinear upsampling (as CrystalNet); any H, W."""

    def __init__(self, in_channels: int, width: int, depth: int):
        super().__init__()
        widths = [width * 2 ** level for level in range(depth)]
        self.down = nn.ModuleList()
        previous = in_channels
        for channels in widths:
            self.down.append(conv_block(previous, channels))
            previous = channels
        self.up = nn.ModuleList(conv_block(widths[level + 1] + widths[level], widths[level])
                                for level in reversed(range(depth - 1)))
        self.multiple = 2 ** (depth - 1)
        self.out_channels = width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        pad_h, pad_w = (-height) % self.multiple, (-width) % self.multiple
        # while tracing (ONNX export) always pad: a Python branch on the size would be frozen into the graph
        if pad_h or pad_w or torch.jit.is_tracing():
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        skips = []
        for level, block in enumerate(self.down):
            if level:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        return x[..., :height, :width]


class RBufferGenerator(nn.Module):
    """B: (opaque (B,Co,H,W), glass (B,L,Cg,H,W)) -> raw head output (B, out, H, W)."""

    def __init__(self, config: GeneratorConfig):
        super().__init__()
        if config.method not in METHODS:
            raise SsnrbError(f"unknown method {config.method!r}; choose one of {', '.join(METHODS)}")
        if config.width < 1 or config.depth < 1:
            raise SsnrbError(f"model width and depth must be positive, got {config.width} and {config.depth}")
        if config.method in POSITION_METHODS and config.base not in SSNRB_BASES:
            raise SsnrbError(f"unknown ssnrb base {config.base!r}; choose one of {', '.join(SSNRB_BASES)}")
        self.config = config
        width = config.width
        self.opaque_position = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
        self.glass_positions = (layout_slice(GLASS_INPUT_LAYOUT, "front.position"),
                                layout_slice(GLASS_INPUT_LAYOUT, "back.position"))
        self.glass_coverage = layout_slice(GLASS_INPUT_LAYOUT, "coverage")
        # Linear(3 -> 16) on each pixel's position, i.e. a 1x1 convolution.
        self.opaque_position_encoding = nn.Conv2d(3, POSITION_ENCODING_CHANNELS, 1)
        self.glass_position_encoding = nn.Conv2d(3, POSITION_ENCODING_CHANNELS, 1)
        opaque_in = config.opaque_channels - 3 + POSITION_ENCODING_CHANNELS
        glass_in = config.glass_channels - 6 + 2 * POSITION_ENCODING_CHANNELS
        self.encoder = UNet(opaque_in, width, config.depth)
        self.layer_net = nn.Sequential(
            nn.Conv2d(width + glass_in, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, width, 1))
        self.decoder = UNet(2 * width, width, config.depth)
        self.head = nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, output_channels(config.method, config.num_objects), 1))

    def features_and_layer_sum(self, opaque: torch.Tensor, glass: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoder's features F of the opaque G-buffer and the per-layer net summed over the glass layers."""
        check_glass_layers(glass)
        features = self.encoder(encode_positions(opaque, [self.opaque_position], self.opaque_position_encoding))
        summed = summed_over_layers(features, glass, self.layer_net, self.glass_positions,
                                    self.glass_position_encoding, self.glass_coverage)
        return features, summed

    def forward(self, opaque: torch.Tensor, glass: torch.Tensor) -> torch.Tensor:
        features, summed = self.features_and_layer_sum(opaque, glass)
        output = self.head(self.decoder(torch.cat([features, summed], dim=1)))
        if self.config.method in POSITION_METHODS and self.config.base == "opaque":
            # the input position is already normalised by the scene box (0 where no opaque surface:
            # the offset then starts from the box centre); hybrid's further channels get no base
            base = opaque[:, self.opaque_position].to(output.dtype)
            output = torch.cat([output[:, :3] + base, output[:, 3:]], dim=1)
        return output


ARCHITECTURES = ("glassnet", "crystalnet")


def build_generator(config: GeneratorConfig) -> nn.Module:
    """B of the config's architecture: RBufferGenerator, or the CrystalNet-like peer (ml/peer.py)."""
    if config.architecture == "crystalnet":
        from .peer import CrystalNetGenerator

        return CrystalNetGenerator(config)
    if config.architecture != "glassnet":
        raise SsnrbError(f"unknown generator architecture {config.architecture!r}; choose one of "
                         f"{', '.join(ARCHITECTURES)}")
    return RBufferGenerator(config)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
