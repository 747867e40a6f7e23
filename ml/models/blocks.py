"""Building blocks shared by B, the CrystalNet-like peer and R: UNet, position encoding, the sum over glass layers."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...errors import SsnrbError
from ...formats.frames import GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT, layout_slice


POSITION_ENCODING_CHANNELS = 16
_FRONT_POSITION = layout_slice(GLASS_INPUT_LAYOUT, "front.position")
_VIEW_DIRECTION = layout_slice(GLASS_INPUT_LAYOUT, "view_direction")
_UNCOVERED = 1e4  # an uncovered layer's depth key: after every covering one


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


def glass_slots(glass: torch.Tensor, coverage: slice) -> torch.Tensor:
    """The glass layers (N, L, C, H, W) packed into as few slots as overlap at any pixel: depth peels.

    Slot k holds, at each pixel, the k-th nearest glass front that covers it (coverage above 0),
    whichever layer it is in, and zeros where fewer cover (as an uncovered pixel of a layer
    reads). The per-layer net then runs once per slot, not once per glass object: 50 gems that
    never overlap cost one pass. Its sum equals the sum over the layers wherever two objects lie
    more than its reach (two 3x3 convolutions) apart, exactly for one layer, and stays free of
    the layers' order. Depth along a pixel's ray is read as front.position . view_direction,
    which grows with the distance in normalised positions too (the box scales each axis by a
    positive factor). While tracing (ONNX) every layer keeps its slot (the empty ones add 0), so
    the graph stays dynamic in L, and packing packed layers changes nothing
    (image_space/glass_slots.py does the same in numpy for the Blender side).
    """
    front, view = glass[:, :, _FRONT_POSITION], glass[:, :, _VIEW_DIRECTION]
    covered = glass[:, :, coverage.start] > 0
    order = torch.sort(torch.where(covered, (front * view).sum(2), _UNCOVERED), dim=1).indices
    if not torch.jit.is_tracing():
        order = order[:, :max(int(covered.sum(1).max()), 1)]
    slots = glass.gather(1, order[:, :, None].expand(-1, -1, glass.shape[2], -1, -1))
    return slots * covered.gather(1, order)[:, :, None].to(glass.dtype)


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


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())




class GlassLayerNetwork(nn.Module):
    """The GlassNet layout's front half, shared by B, the peer and R: encode the opaque G-buffer, sum over glass layers.

    Holds where the positions sit in the inputs, their learned Linear(3 -> 16) encodings,
    and the permutation-invariant sum over glass layers. A subclass builds ``encoder``
    (opaque G-buffer [+ extra channels] -> features) and ``layer_net``, and what follows.
    """

    encoder: nn.Module
    layer_net: nn.Module

    def __init__(self, config, extra_opaque_channels: int = 0):
        super().__init__()
        if config.width < 1 or config.depth < 1:
            raise SsnrbError(f"model width and depth must be positive, got {config.width} and {config.depth}")
        self.config = config
        self.opaque_position = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
        self.glass_positions = (layout_slice(GLASS_INPUT_LAYOUT, "front.position"),
                                layout_slice(GLASS_INPUT_LAYOUT, "back.position"))
        self.glass_coverage = layout_slice(GLASS_INPUT_LAYOUT, "coverage")
        # Linear(3 -> 16) on each pixel's position, i.e. a 1x1 convolution.
        self.opaque_position_encoding = nn.Conv2d(3, POSITION_ENCODING_CHANNELS, 1)
        self.glass_position_encoding = nn.Conv2d(3, POSITION_ENCODING_CHANNELS, 1)
        self.opaque_in = config.opaque_channels - 3 + POSITION_ENCODING_CHANNELS + extra_opaque_channels
        self.glass_in = config.glass_channels - 6 + 2 * POSITION_ENCODING_CHANNELS

    def features_and_layer_sum(self, opaque: torch.Tensor, glass: torch.Tensor,
                               opaque_extra: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoder's features F of the opaque G-buffer and the per-layer net summed over the glass layers."""
        check_glass_layers(glass)
        opaque_in = encode_positions(opaque, [self.opaque_position], self.opaque_position_encoding)
        if opaque_extra is not None:
            opaque_in = torch.cat([opaque_in, opaque_extra], dim=1)
        features = self.encoder(opaque_in)
        if getattr(self.config, "glass_slots", False):
            glass = glass_slots(glass, self.glass_coverage)
        summed = summed_over_layers(features, glass, self.layer_net, self.glass_positions,
                                    self.glass_position_encoding, self.glass_coverage)
        return features, summed


class RBufferNetwork(GlassLayerNetwork):
    """Any B (GlassNet layout or the peer): (opaque, glass) -> raw head output, with ``config`` (method, bounds ...)."""
