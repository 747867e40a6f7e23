"""R-buffer metrics, one implementation for tests, training logs, reports and benchmarks.

Every metric is a masked mean accumulated over frames as (sum, pixel count), so a split's
value weights pixels equally whatever the batch size. Metrics of images (SSIM, FLIP,
LPIPS ...) join here as further entries of ``rbuffer_metrics`` or as siblings.

- ``r_l1``: the paper's R.L1: L1 between the R-buffer texture from the ground truth (the
  method's own lookup applied to the ray-traced target: screen-space lookup at
  Proj(target.position) for screen-space methods, so the oracle scores 0; the object
  texture at target UV/index for ``uv``) and from the prediction, on valid glass pixels.
  For ``hybrid`` (and its reference ``hybrid_oracle``, the hybrid lookup of the ray-traced
  target) the ground truth goes through the same combined lookup: the screen lookup at
  Proj(target) where the target is visible, the object texture at the target UV where it is
  off-screen or occluded (ml/refraction/fallback.py), so hybrid_oracle scores 0. That reference is the
  hybrid's own; to compare hybrid with the others use ``albedo_l1``.
- ``albedo_l1``: L1 against ``target.albedo``, the ray-traced refracted albedo: the one
  reference shared by every method (the oracle's value is the floor of screen-space methods).
- ``coordinate_error``: mean distance in scene units between predicted and target world
  position (``ssnrb``, ``analytic``); ``ndc_error`` the same in NDC (``ssnrb``, ``screen``, ``analytic``);
  ``uv_error`` and ``index_accuracy`` for ``uv``; ``hybrid`` reports all of them.
- ``fallback_fraction`` (``hybrid``, ``hybrid_oracle``): share of supervised glass pixels
  whose R-buffer came from the UV lookup.
- ``offscreen_fraction``: share of valid glass pixels whose lookup is flagged (off-screen,
  behind the camera, or background class for ``uv``).
"""

from __future__ import annotations

import torch

from ..refraction.references import HYBRID_LOOKUPS, REFERENCES, reference_rbuffer, reference_result

from ..models.inference import generator_output, model_bounds, rbuffer_from_output
from ..data.refraction_frames import supervised_mask
from ..models.losses import target_ndc


class MaskedMean:
    def __init__(self):
        self.total = 0.0
        self.count = 0.0

    def add(self, per_pixel: torch.Tensor, mask: torch.Tensor) -> None:
        """per_pixel (B,1,H,W) values, mask (B,1,H,W) bool."""
        mask = mask.to(per_pixel.dtype)
        self.total += float((per_pixel * mask).sum())
        self.count += float(mask.sum())

    def value(self) -> float | None:
        return self.total / self.count if self.count else None


def frames_key(name: str) -> str:
    """evaluate_split's key of a metric's per-frame values."""
    return f"{name}_frames"


class FrameMeans(MaskedMean):
    """A MaskedMean that also keeps each frame's own mean (None for a frame with no pixel in the mask)."""

    def __init__(self):
        super().__init__()
        self.frames: list[float | None] = []

    def add(self, per_pixel: torch.Tensor, mask: torch.Tensor) -> None:
        super().add(per_pixel, mask)
        weights = mask.to(per_pixel.dtype)
        totals, counts = (per_pixel * weights).flatten(1).sum(1), weights.flatten(1).sum(1)
        self.frames += [float(t / c) if c else None for t, c in zip(totals.tolist(), counts.tolist())]


def mean_abs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().mean(dim=1, keepdim=True)


def distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).norm(dim=1, keepdim=True)


def rbuffer_metrics(method: str, result: dict, batch: dict, accumulators: dict[str, MaskedMean],
                    object_textures: list | None = None, bounds=None, where: torch.Tensor | None = None) -> None:
    """Add one batch's metrics of a method (or reference) into ``accumulators``.

    ``bounds`` (the scene box) is needed by hybrid's reference only; ``where`` (B,1,H,W)
    bool restricts every metric to those pixels (a stratum).
    """
    mask = supervised_mask(batch)
    if where is not None:
        mask = mask & where

    def add(name, values, where=mask):
        accumulators.setdefault(name, MaskedMean()).add(values, where)

    reference_method = method if method in HYBRID_LOOKUPS else ("uv" if method == "uv" else "oracle")
    reference = reference_rbuffer(reference_method, batch, object_textures, bounds)
    add("r_l1", mean_abs(result["rbuffer_texture"], reference))
    add("albedo_l1", mean_abs(result["rbuffer_texture"], batch["target_albedo"]))
    add("offscreen_fraction", (~result["valid"]).to(torch.float32))
    if "fallback" in result:
        add("fallback_fraction", result["fallback"].to(torch.float32))
    if method in ("ssnrb", "hybrid", "analytic"):
        add("coordinate_error", distance(result["coordinates"], batch["target_position"]))
    if method in ("ssnrb", "screen", "hybrid", "analytic"):
        ndc, defined = target_ndc(batch)
        add("ndc_error", distance(result["ndc"], ndc), mask & defined)
    if method == "hybrid":
        add("uv_error", mean_abs(result["uv"], batch["target_uv"]))
        correct = result["object_index"] == batch["target_object_index"].round().long()
        add("index_accuracy", correct.to(torch.float32))
    if method == "uv":
        add("uv_error", mean_abs(result["coordinates"], batch["target_uv"]))
        correct = result["object_index"] == batch["target_object_index"].round().long()
        add("index_accuracy", correct.to(torch.float32))


def evaluate_split(source, frames, batch_size: int = 8, device: str | torch.device = "cpu",
                   loss_tv_weight: float | None = None, per_frame: tuple[str, ...] = ()) -> dict:
    """Metrics of a trained generator or a reference name ('oracle', 'identity', 'analytic') on a RefractionFrames.

    With ``loss_tv_weight`` (generators only) the training loss is reported as ``loss`` too; the metrics named
    in ``per_frame`` also as ``frames_key(name)``, one value per frame in the split's order.
    """
    from ..models.losses import generator_loss
    from ..models.blocks import RBufferNetwork

    accumulators: dict[str, MaskedMean] = {name: FrameMeans() for name in per_frame}
    loss_total, loss_frames = 0.0, 0
    is_model = isinstance(source, RBufferNetwork)
    if not is_model and source not in REFERENCES:
        raise ValueError(f"source must be a generator or one of {REFERENCES}, got {source!r}")
    method = source.config.method if is_model else source
    # the output is normalised by the box the model was trained in, not by this dataset's
    bounds = (model_bounds(source) or frames.bounds) if is_model else frames.bounds
    textures = None
    if method in ("uv",) + HYBRID_LOOKUPS:
        textures = [t.to(device) for t in frames.object_textures()]
    if is_model:
        was_training = source.training
        source.eval()
    try:
        with torch.no_grad():
            for start in range(0, len(frames), batch_size):
                batch = frames.batch(range(start, min(start + batch_size, len(frames))))
                batch = {k: v.to(device) for k, v in batch.items()}
                if is_model:
                    output = generator_output(source, batch).float()
                    result = rbuffer_from_output(method, output, batch, bounds, textures)
                    if loss_tv_weight is not None:
                        loss, _ = generator_loss(method, output, batch, bounds, loss_tv_weight)
                        loss_total += float(loss) * len(output)
                        loss_frames += len(output)
                else:
                    result = reference_result(source, batch, bounds, textures)
                rbuffer_metrics(method, result, batch, accumulators, textures, bounds)
    finally:
        if is_model:
            source.train(was_training)
    metrics = {"loss": loss_total / loss_frames} if loss_frames else {}
    metrics.update({name: accumulator.value() for name, accumulator in accumulators.items()})
    metrics.update({frames_key(name): accumulators[name].frames for name in per_frame})
    return metrics
