"""From G-buffers and camera to the R-buffer: one call, used by training, the preview and R."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ...errors import SsnrbError
from ...vocabulary import RBUFFER_SOURCES
from ...formats.frames import SceneBounds
from ..refraction.fallback import hybrid_rbuffer
from ..data.refraction_frames import supervised_mask
from ..device import to_device
from ..refraction.references import reference_rbuffer
from .blocks import RBufferNetwork
from .checkpoint import load_checkpoint
from .generator import TEXTURE_METHODS
from ..refraction.prior import prior_channels
from ..refraction.projection import NDC_LIMIT, lookup, project_to_ndc, uv_lookup
from ..refraction.upsample import glass_guide, guided_upsample, point_sampled


def _batched(frame_tensors: dict) -> tuple[dict, bool]:
    single = frame_tensors["opaque"].ndim == 3
    if not single:
        return frame_tensors, False
    return {k: (v[None] if isinstance(v, torch.Tensor) and v.ndim > 0 else v) for k, v in frame_tensors.items()}, True


def model_bounds(model: RBufferNetwork) -> SceneBounds | None:
    """The scene box the model's ssnrb head was trained in (from its config)."""
    bounds = model.config.bounds
    return SceneBounds(tuple(bounds["min"]), tuple(bounds["max"])) if bounds else None


def generator_arguments(model: RBufferNetwork, batch: dict, bounds: SceneBounds | None = None) -> tuple:
    """B's forward arguments for a batch: (opaque, glass), plus the prior on the analytic base (the batch's, else
    computed now from the batch and ``bounds``, by default the model's own scene box)."""
    if model.config.base != "analytic":
        return batch["opaque"], batch["glass"]
    prior = batch.get("prior")
    if prior is None:
        bounds = bounds or model_bounds(model)
        if bounds is None:
            raise SsnrbError("this B's config has no scene bounds; the analytic prior needs them")
        prior = prior_channels(batch, bounds)
    return batch["opaque"], batch["glass"], prior.to(batch["opaque"].device)


def generator_output(model: RBufferNetwork, batch: dict, network: torch.nn.Module | None = None,
                     bounds: SceneBounds | None = None) -> torch.Tensor:
    """B's raw head output for a batch (``network``: what runs the forward, e.g. a DDP wrapper of ``model``)."""
    return (model if network is None else network)(*generator_arguments(model, batch, bounds))


def rbuffer_from_output(method: str, output: torch.Tensor, batch: dict, bounds: SceneBounds | None = None,
                        object_textures: list | None = None) -> dict:
    """Turn B's raw head output into coordinates, NDC, R-buffer texture and validity.

    - ssnrb: coordinates are world positions (scene units); NDC = Proj(coordinates);
    - screen: coordinates are the predicted NDC themselves;
    - uv: coordinates are UV, ``object_index`` the argmax class; ``ndc`` is None.
    - hybrid: coordinates are world positions, plus ``uv`` and ``object_index``; the texture
      is the screen lookup at Proj(coordinates) where that point is visible, the object
      texture at the UV where not (ml/refraction/fallback.py); ``fallback`` (B,1,H,W) bool marks the
      glass pixels that used the UV lookup.
    ``valid`` = glass pixel & the lookup is meaningful (in the frustum; for uv, an object
    was predicted; for hybrid, either the screen lookup or an object was). The texture is
    zero outside the glass mask.
    """
    output = output.float()
    glass = batch["glass_mask"] > 0.5
    result = {}
    if method == "ssnrb":
        if bounds is None:
            raise SsnrbError("the ssnrb method needs the scene bounds to turn its output into world positions")
        coordinates = bounds.denormalise(output[:, :3])
        ndc, in_frustum = project_to_ndc(coordinates, batch["V"], batch["P"])
        texture = lookup(batch["screen"], ndc)
    elif method == "screen":
        coordinates = output[:, :2]
        ndc = coordinates.clamp(-NDC_LIMIT, NDC_LIMIT)
        in_frustum = (ndc.abs() <= 1.0).all(dim=1, keepdim=True)
        texture = lookup(batch["screen"], ndc)
    elif method == "uv":
        if not object_textures:
            raise SsnrbError("the uv method needs the opaque objects' albedo textures (dataset object_textures/)")
        coordinates = output[:, :2]
        index = output[:, 2:].argmax(dim=1, keepdim=True)
        ndc, in_frustum = None, index > 0
        texture = uv_lookup(object_textures, coordinates, index)
        result["object_index"] = index
    elif method == "hybrid":
        if bounds is None or not object_textures:
            raise SsnrbError("the hybrid method needs the scene bounds and the opaque objects' albedo textures "
                             "(dataset object_textures/)")
        coordinates = bounds.denormalise(output[:, :3])
        uv, index = output[:, 3:5], output[:, 5:].argmax(dim=1, keepdim=True)
        hybrid = hybrid_rbuffer(coordinates, uv, index, batch, bounds, object_textures)
        ndc, texture = hybrid["ndc"], hybrid["texture"]
        in_frustum = torch.where(hybrid["fallback"], index > 0, torch.ones_like(hybrid["fallback"]))
        result.update(uv=uv, object_index=index, fallback=hybrid["fallback"] & glass)
    else:
        raise SsnrbError(f"unknown method {method!r}")
    result.update(coordinates=coordinates, ndc=ndc, rbuffer_texture=texture * glass, valid=glass & in_frustum)
    return result


def predict_rbuffer(model_or_checkpoint, frame_tensors: dict, object_textures: list | None = None) -> dict:
    """B's R-buffer for one frame (tensors of RefractionFrames[i]) or a batch of them.

    model_or_checkpoint: an RBufferNetwork (its config carries method and bounds) or
    the path of a checkpoint / run folder. Returns dict(coordinates, ndc, rbuffer_texture,
    valid[, object_index]) with the input's batching (no batch axis for a single frame).
    """
    if isinstance(model_or_checkpoint, (str, os.PathLike)):
        from .checkpoint import load_generator

        model = load_generator(model_or_checkpoint)
    elif isinstance(model_or_checkpoint, RBufferNetwork):
        model = model_or_checkpoint
    else:
        raise SsnrbError(f"expected a trained R-buffer generator or a checkpoint path, got {type(model_or_checkpoint)}")
    config = model.config
    bounds = model_bounds(model)
    batch, single = _batched(frame_tensors)
    parameter = next(model.parameters())
    batch = {k: (v.to(parameter.device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            output = generator_output(model, batch)
            result = rbuffer_from_output(config.method, output, batch, bounds, object_textures)
    finally:
        model.train(was_training)
    if single:
        result = {k: (v[0] if isinstance(v, torch.Tensor) else v) for k, v in result.items()}
    return result


def load_generator_run(path) -> tuple[torch.nn.Module, dict]:
    """A frozen B and a description of it for R's config: {run, checkpoint, step, method, size, weights_sha256}."""
    model, config, _ = load_checkpoint(path, kind="generator")
    model.eval().requires_grad_(False)
    checkpoint = Path(config["_path"]).resolve()  # R's config keeps it: a resume from another folder finds B
    info = {"run": str(checkpoint.parent), "checkpoint": str(checkpoint), "step": config["step"],
            "method": config["method"], "size": config["size"],
            "weights_sha256": config["files"]["weights"]["sha256"],
            "dataset_hash": (config.get("dataset") or {}).get("content_hash")}
    return model, info


def truth_rbuffer(method: str, batch: dict, object_textures: list | None, bounds=None) -> torch.Tensor:
    """The ground-truth R-buffer texture through the method's own lookup, 0 where no target exists."""
    return reference_rbuffer(method, batch, object_textures, bounds) * supervised_mask(batch)


def rbuffer_textures(method: str, source: str, frames, generator=None,
                     device: torch.device | str = "cpu", batch_size: int = 8) -> torch.Tensor | None:
    """Every frame's R-buffer texture (N,3,H,W) on the CPU, computed once; None for glassnet.

    source "truth" needs only the method; "predicted" runs the frozen generator B.
    """
    if method == "glassnet":
        return None
    if source not in RBUFFER_SOURCES:
        raise SsnrbError(f"unknown R-buffer source {source!r}; choose one of {', '.join(RBUFFER_SOURCES)}")
    if source == "predicted" and generator is None:
        raise SsnrbError("the predicted R-buffer source needs a trained generator B (--generator RUN)")
    textures = [t.to(device) for t in frames.object_textures()] if method in TEXTURE_METHODS else None
    bounds = model_bounds(generator) if generator is not None else None
    out = []
    with torch.inference_mode():
        for start in range(0, len(frames), batch_size):
            batch = to_device(frames.batch(list(range(start, min(start + batch_size, len(frames))))), device)
            if source == "truth":
                texture = truth_rbuffer(method, batch, textures, frames.frames.bounds)
            else:
                output = generator_output(generator, batch).float()
                texture = rbuffer_from_output(method, output, batch, bounds or frames.frames.bounds,
                                              textures)["rbuffer_texture"]
            out.append(texture.float().cpu())
    return torch.cat(out)




def generator_output_at(model: RBufferNetwork, batch: dict, factor: int = 1, bounds: SceneBounds | None = None
                        ) -> torch.Tensor:
    """B's raw head output at full resolution from B run on every ``factor``-th pixel (ml/refraction/upsample.py).

    The analytic prior, where B takes one, is computed at the internal resolution too (a prior in
    ``batch`` is not reused): the network and its prior both cost 1/factor^2 of the pixels.
    """
    if factor == 1:
        return generator_output(model, batch, bounds=bounds)
    low = point_sampled({k: v for k, v in batch.items() if k != "prior"}, factor)
    output = generator_output(model, low, bounds=bounds).float()
    return guided_upsample(output, glass_guide(batch["glass"].float()), factor)
