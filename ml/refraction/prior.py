"""The analytic prior as B's input and base: where physics says each glass pixel's ray lands, and how sure it is.

B with ``base="analytic"`` (ml/models/generator.py) receives these channels beside the
opaque G-buffer and predicts an offset from the prior's position (ssnrb, hybrid) or from
its NDC (screen), so the network only corrects what the image-space tracer gets wrong.
Where the prior fails (off-screen exit, no hit, total internal reflection) the base is the
opaque position at the pixel, i.e. refraction ignored, and the reason tells B so.
"""

from __future__ import annotations

import torch

from ...formats.frames import SceneBounds
# the layout is the image-space layer's (formats/refraction_prior.py); re-exported for this module's importers
from ...formats.refraction_prior import (PRIOR_CHANNELS, PRIOR_LAYOUT, PRIOR_NDC, PRIOR_POSITION,  # noqa: F401
    REASON_NO_HIT, REASON_OFF_SCREEN, REASON_TIR)
from ...image_space import analytic_prior
from .analytic import as_arrays


def prior_channels(batch: dict, bounds: SceneBounds) -> torch.Tensor:
    """(N, PRIOR_CHANNELS, H, W): the prior's position (normalised by ``bounds``), its NDC, validity, failure reason.

    ``batch`` holds B's inputs and the camera (RefractionFrames.batch): the prior is computed
    from them alone, so it exists at run time as it does in training; the Blender preview
    calls the same analytic_prior.prior_channels on the same arrays.
    """
    channels = analytic_prior.prior_channels(as_arrays(batch), bounds)
    return torch.from_numpy(channels).to(batch["opaque"].device)


class FramesWithPrior:
    """A RefractionFrames whose batches carry ``prior`` (prior_channels), computed once per frame and kept."""

    def __init__(self, frames):
        self.frames = frames
        self._priors: dict[int, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getattr__(self, name):  # bounds, manifest, object_textures, num_objects ... of the wrapped frames
        return getattr(self.frames, name)

    def __getitem__(self, position: int) -> dict:
        return self.batch([position], squeeze=True)

    def batch(self, positions, squeeze: bool = False) -> dict:
        positions = [int(p) for p in positions]
        batch = self.frames.batch(positions)
        missing = [i for i, p in enumerate(positions) if p not in self._priors]
        if missing:
            part = {k: (v[missing] if isinstance(v, torch.Tensor) and v.ndim > 0 else v) for k, v in batch.items()}
            for i, prior in zip(missing, prior_channels(part, self.frames.bounds)):
                self._priors[positions[i]] = prior
        batch["prior"] = torch.stack([self._priors[p] for p in positions])
        if squeeze:
            batch = {k: (v[0] if isinstance(v, torch.Tensor) and v.ndim > 0 else v) for k, v in batch.items()}
        return batch
