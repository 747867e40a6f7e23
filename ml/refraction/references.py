"""R-buffers that need no trained B: the traced target's (oracle), the glass pixel's own (identity), the analytic prior's, hybrid's oracle."""

from __future__ import annotations

import torch

from ...vocabulary import REFERENCE_METHODS
from .fallback import hybrid_rbuffer
from .analytic import analytic_refraction
from .projection import identity, lookup, oracle, project_to_ndc, uv_lookup


REFERENCES = REFERENCE_METHODS


# methods and references whose R.L1 is measured against the combined screen/UV reference
HYBRID_LOOKUPS = ("hybrid", "hybrid_oracle")


def hybrid_reference(batch: dict, bounds, object_textures: list) -> dict:
    """The hybrid lookup of the ray-traced target (texture, fallback mask ...; see fallback.hybrid_rbuffer)."""
    return hybrid_rbuffer(batch["target_position"], batch["target_uv"], batch["target_object_index"], batch,
                          bounds, object_textures)


def reference_rbuffer(method: str, batch: dict, object_textures: list | None = None, bounds=None) -> torch.Tensor:
    """The R-buffer texture that the method's lookup produces from the ground truth."""
    if method in HYBRID_LOOKUPS:
        return hybrid_reference(batch, bounds, object_textures)["texture"]
    if method == "uv":
        return uv_lookup(object_textures, batch["target_uv"], batch["target_object_index"])
    return oracle(batch["screen"], batch["target_position"], batch["V"], batch["P"])[0]


def reference_result(name: str, batch: dict, bounds=None, object_textures: list | None = None) -> dict:
    """The non-neural references in the shape of inference.rbuffer_from_output's result."""
    glass = batch["glass_mask"] > 0.5
    if name == "hybrid_oracle":
        hybrid = hybrid_reference(batch, bounds, object_textures)
        index_known = batch["target_object_index"].round() > 0
        valid = glass & torch.where(hybrid["fallback"], index_known, torch.ones_like(index_known))
        return {"rbuffer_texture": hybrid["texture"] * glass, "valid": valid, "fallback": hybrid["fallback"] & glass}
    if name == "analytic":  # the non-learned prior: needs the scene bounds of the batch
        prior = analytic_refraction(batch, bounds)
        ndc, in_frustum = project_to_ndc(prior["position"], batch["V"], batch["P"])
        return {"rbuffer_texture": lookup(batch["screen"], ndc) * glass, "valid": glass & in_frustum & prior["valid"],
                "coordinates": prior["position"], "ndc": ndc, "reason": prior["reason"]}
    height, width = glass.shape[-2:]
    texture, in_frustum = (oracle(batch["screen"], batch["target_position"], batch["V"], batch["P"])
                           if name == "oracle" else identity(batch["screen"], height, width))
    return {"rbuffer_texture": texture * glass, "valid": glass & in_frustum}


