"""From G-buffers and camera to the R-buffer: one call, used by training, the preview and R."""

from __future__ import annotations

import os

import torch

from ..errors import SsnrbError
from .dataset import SceneBounds
from .fallback import hybrid_rbuffer
from .models import RBufferGenerator
from .projection import NDC_LIMIT, lookup, project_to_ndc, uv_lookup


def _batched(frame_tensors: dict) -> tuple[dict, bool]:
    single = frame_tensors["opaque"].ndim == 3
    if not single:
        return frame_tensors, False
    return {k: (v[None] if isinstance(v, torch.Tensor) and v.ndim > 0 else v) for k, v in frame_tensors.items()}, True


def model_bounds(model: RBufferGenerator) -> SceneBounds | None:
    """The scene box the model's ssnrb head was trained in (from its config)."""
    bounds = model.config.bounds
    return SceneBounds(tuple(bounds["min"]), tuple(bounds["max"])) if bounds else None


def rbuffer_from_output(method: str, output: torch.Tensor, batch: dict, bounds: SceneBounds | None = None,
                        object_textures: list | None = None) -> dict:
    """Turn B's raw head output into coordinates, NDC, R-buffer texture and validity.

    - ssnrb: coordinates are world positions (scene units); NDC = Proj(coordinates);
    - screen: coordinates are the predicted NDC themselves;
    - uv: coordinates are UV, ``object_index`` the argmax class; ``ndc`` is None.
    - hybrid: coordinates are world positions, plus ``uv`` and ``object_index``; the texture
      is the screen lookup at Proj(coordinates) where that point is visible, the object
      texture at the UV where not (ml/fallback.py); ``fallback`` (B,1,H,W) bool marks the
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

    model_or_checkpoint: an RBufferGenerator (its config carries method and bounds) or
    the path of a checkpoint / run folder. Returns dict(coordinates, ndc, rbuffer_texture,
    valid[, object_index]) with the input's batching (no batch axis for a single frame).
    """
    if isinstance(model_or_checkpoint, (str, os.PathLike)):
        from .checkpoint import load_generator

        model = load_generator(model_or_checkpoint)
    elif isinstance(model_or_checkpoint, RBufferGenerator):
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
            output = model(batch["opaque"], batch["glass"])
            result = rbuffer_from_output(config.method, output, batch, bounds, object_textures)
    finally:
        model.train(was_training)
    if single:
        result = {k: (v[0] if isinstance(v, torch.Tensor) else v) for k, v in result.items()}
    return result
