"""The peer architecture: a CrystalNet-like R-buffer generator (``--architecture crystalnet``).

    python -m ssnrb train DATASET --method uv --size m --architecture crystalnet --out RUN

CrystalNet's B (its public release) at its published widths:
learned position encodings (Linear 3 -> 16 per pixel), a shared encoder UNet (base width
32, 4 levels at size m) narrowed to 8 feature channels, a per-layer network
(conv 64 -> 128 -> 64 -> 32 on cat(features, glass layer i)) whose outputs are masked by
the layer's coverage and summed over the layers, then -> 16, and *three decoders*: UNets
of the same width on cat(features, summed), each refined by a small conv head:

- UV (2 channels) and object-index logits (objects + 1, 0 = background): the ``uv``
  method's output, so ``forward`` returns exactly what RBufferGenerator(method="uv")
  returns and inference, metrics, R and the benches treat both alike;
- a third decoder that CrystalNet uses for the refracted *normal*. Our dataset has no
  refracted-normal target, so here it predicts the target **world position normalised
  by the scene bounds** (3 channels), supervised by L1 at weight 2 in place of
  CrystalNet's 2 * L1(normal): an auxiliary task of the same size and weight. It is not
  used at inference.

Only method ``uv`` exists for this architecture (CrystalNet predicts UV). The size sets
the base width and depth as for B (models.SIZES; m = CrystalNet's 32 / 4 levels).

The auxiliary output reaches the trainer without a second forward pass: in training mode
``forward`` keeps its last position prediction in ``auxiliary_position`` and
``auxiliary_loss`` (called by ml/train/train_generator.py for every model; 0 for other architectures)
turns it into the weighted L1.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ...errors import SsnrbError
from .blocks import RBufferNetwork, UNet
from .generator import output_channels

ARCHITECTURE = "crystalnet"
FEATURE_CHANNELS = 8  # CrystalNet's UNet(37 -> 8)
SUMMED_CHANNELS = 16  # ... summed over the layers, then -> 16
POSITION_WEIGHT = 2.0  # CrystalNet's weight of its third (normal) decoder's L1


def _head(width: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
                         nn.Conv2d(width, out_channels, 1))


class CrystalNetGenerator(RBufferNetwork):
    """(opaque (B,Co,H,W), glass (B,L,Cg,H,W)) -> uv head output (B, 2 + objects + 1, H, W).

    Shares B's inputs, position encodings and layer sum (RBufferNetwork), so metrics and
    inference take it as any B; its encoder, layer net and three decoders are its own.
    """

    def __init__(self, config):
        if config.method != "uv":
            raise SsnrbError(f"the {ARCHITECTURE} architecture predicts UV (CrystalNet's method): use --method uv, "
                             f"not {config.method!r}")
        super().__init__(config)
        width, opaque_in, glass_in = config.width, self.opaque_in, self.glass_in
        self.encoder = nn.Sequential(UNet(opaque_in, width, config.depth), nn.Conv2d(width, FEATURE_CHANNELS, 1))
        self.layer_net = nn.Sequential(
            nn.Conv2d(FEATURE_CHANNELS + glass_in, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, 4 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(4 * width, 2 * width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * width, width, 1))
        self.layer_reduce = nn.Conv2d(width, SUMMED_CHANNELS, 1)
        decoder_in = FEATURE_CHANNELS + SUMMED_CHANNELS
        self.uv_decoder = nn.Sequential(UNet(decoder_in, width, config.depth), _head(width, 2))
        self.index_decoder = nn.Sequential(UNet(decoder_in, width, config.depth),
                                           _head(width, output_channels("uv", config.num_objects) - 2))
        self.position_decoder = nn.Sequential(UNet(decoder_in, width, config.depth), _head(width, 3))
        self.auxiliary_position: torch.Tensor | None = None

    def forward(self, opaque: torch.Tensor, glass: torch.Tensor) -> torch.Tensor:
        features, summed = self.features_and_layer_sum(opaque, glass)
        shared = torch.cat([features, self.layer_reduce(summed)], dim=1)
        # the position decoder only trains (its output is not used at inference)
        self.auxiliary_position = self.position_decoder(shared) if self.training else None
        return torch.cat([self.uv_decoder(shared), self.index_decoder(shared)], dim=1)


def auxiliary_loss(model: nn.Module, batch: dict, bounds) -> tuple[torch.Tensor | float, dict[str, float]]:
    """The peer's third-decoder term (weight * masked L1 to the normalised target position); 0 otherwise."""
    position = getattr(model, "auxiliary_position", None)
    if position is None:
        return 0.0, {}
    from .losses import masked_l1
    from ..data.refraction_frames import supervised_mask

    l1 = masked_l1(position.float(), bounds.normalise(batch["target_position"]), supervised_mask(batch))
    return POSITION_WEIGHT * l1, {"position_l1": float(l1.detach())}
