"""The `analytic` refraction prior on torch batches: image_space/analytic_prior.py, the one implementation.

The prior (Wyman 2005 two interfaces, Davis & Wyman 2007 internal reflection, McGuire & Mara
2014 screen-space march; that module's docstring says how) is numpy code, because the Blender
preview runs it in a Python without torch and must feed B the prior B was trained on. Training
computes it once per frame (prior.FramesWithPrior keeps it), so here it only needs to take and
give tensors: the batch goes to the CPU in float32 and the result comes back on its device.
"""

from __future__ import annotations

import torch

from ...formats.frames import SceneBounds
# the prior's options and reason codes; re-exported for this module's importers
from ...formats.refraction_prior import (REASON_NAMES, REASON_NO_HIT, REASON_OFF_SCREEN, REASON_OK,  # noqa: F401
    REASON_TIR, AnalyticOptions)
from ...image_space import analytic_prior

_INPUTS = ("opaque", "glass", "V", "P")


def as_arrays(batch: dict) -> dict:
    """B's inputs and the camera of a batch (RefractionFrames.batch's tensors), and the glass objects' triangles
    where it has them, as float32 numpy arrays; a batch of depth peels also its ``glass_slot`` (int64)."""
    names = _INPUTS + (("glass_mesh",) if batch.get("glass_mesh") is not None else ())
    arrays = {name: batch[name].detach().to("cpu", torch.float32).numpy() for name in names}
    if batch.get("glass_slot") is not None:
        arrays["glass_slot"] = batch["glass_slot"].detach().to("cpu", torch.int64).numpy()
    return arrays


def analytic_refraction(batch: dict, bounds: SceneBounds, options: AnalyticOptions | None = None) -> dict:
    """Image-space refraction of a batch of B's inputs, no learned weights.

    ``batch``: RefractionFrames.batch's dict (``opaque`` (N,C,H,W), ``glass`` (N,L,Cg,H,W) with
    positions normalised by ``bounds``, ``V``, ``P`` (N,4,4); other keys are ignored).
    Returns {``position`` (N,3,H,W) float32 world position of the opaque point reached after
    refraction, ``valid`` (N,1,H,W) bool, ``reason`` (N,1,H,W) int64: REASON_OK,
    REASON_OFF_SCREEN, REASON_NO_HIT or REASON_TIR} on the batch's device; what each holds
    where the prior fails is analytic_prior.analytic_refraction's. Not differentiable: an
    input or a base for B, not part of its graph.
    """
    device = batch["opaque"].device
    traced = analytic_prior.analytic_refraction(as_arrays(batch), bounds, options)
    return {name: torch.from_numpy(traced[name]).to(device) for name in ("position", "valid", "reason")}
