"""The gate a bake passes before it ships: the trained B only where it beats B without a network.

    RUN/step_*.json                  the trained B (a resumed train continues it)
    RUN/candidates/prior/            B of size none on the analytic base: the refraction prior alone
    RUN/candidates/straight/         B of size none on the opaque base: the point straight behind the glass,
                                     i.e. refraction ignored
    RUN/shipped.json                 each candidate's val numbers, the one shipped and why
    RUN/bake_error.png               the shipped candidate's albedo error on the val frame with the most glass

Each candidate is scored on the val frames with the metrics ``score`` reports (ml/eval/rbuffer_metrics.py);
the one with the lowest albedo L1 (the error against the ray-traced albedo, the one reference every
method shares) ships, a network-free one winning over a trained B within TIE_TOLERANCE, or where the trained
B's gain is not at least SIGNIFICANCE standard errors of its frame-by-frame spread (a gain a few val frames
carry does not carry over to frames the gate never saw).
formats/run_folder.resolve_checkpoint reads shipped.json, so ``score RUN``, ``onnx RUN`` and the preview take the
shipped candidate.

stall_rule is the same choice made early: train stops a B on the analytic base at its first validation from
STALL_STEPS on that the gate would not ship against the prior.
"""

from __future__ import annotations

import math
from pathlib import Path

from ...errors import SsnrbError
from ...formats import contract
from ...formats.frames import GLASS_AS_STORED
from ...formats.run_folder import (CANDIDATES_DIR, ERROR_IMAGE_NAME, SHIPPED_NAME, TRAINED_CANDIDATE,
    list_checkpoints, read_checkpoint_config)
from ...vocabulary import BASE_ONLY_SIZE
from ..eval.rbuffer_metrics import frames_key

# the network-free candidates; a trained B ships only where it beats the best of them by more than this share
CANDIDATE_BASES = {"straight": "opaque", "prior": "analytic"}
TIE_TOLERANCE = 0.005
# how many standard errors of the per-frame differences a trained B's mean val gain must reach (a paired t of 2;
# bench/results/design_choices.md); needs MIN_PAIRED_FRAMES val frames, else the mean alone decides
SIGNIFICANCE = 2.0
MIN_PAIRED_FRAMES = 3
GATED_METHODS = ("ssnrb",)  # the heads a network-free B can stand in for (ml/models/generator.BASE_ONLY_BASES)
SCORED = ("albedo_l1", "r_l1", "coordinate_error", "offscreen_fraction")
PER_FRAME = ("albedo_l1",)  # also kept per val frame, for choose's paired test
PER_FRAME_KEYS = tuple(frames_key(name) for name in PER_FRAME)
ALBEDO_FRAMES = frames_key("albedo_l1")
ERROR_SCALE = 0.5  # albedo L1 drawn white; fixed, so two bakes' images compare
NO_TARGET_COLOUR = (0.15, 0.25, 0.6)  # glass pixels whose ray the tracer could not follow: not scored


# train's default with the gate on (stall_rule): where B learns (hemisphere) it beats the prior from its first
# validation, where it does not (bunny, buddha, gem) it never leaves it (bench/results/training_curve.md)
STALL_STEPS = 400


def stall_rule(dataset_dir, stall_steps: int = STALL_STEPS, device: str = "auto", cache: bool = True):
    """train's ``stop_when`` (run_loop): from ``stall_steps`` on, a validation that finds B no better than the prior
    alone (choose's tie rule; the prior, B of size none, scored once on the same val frames, when first needed)
    ends the run, since the gate would ship the prior. -> stop_when(step, val) -> reason or None."""
    prior: dict = {}

    def stop_when(step: int, val: dict) -> str | None:
        trained = val.get("albedo_l1")
        if step < stall_steps or trained is None:
            return None
        if "albedo_l1" not in prior:
            prior.update(_prior_on_val(dataset_dir, device, cache))
        if prior.get("albedo_l1") is None or prior["albedo_l1"] > trained * (1.0 + TIE_TOLERANCE):
            return None
        return (f"at step {step} B's val albedo L1 {trained:.4f} is no better than the prior's "
                f"{prior['albedo_l1']:.4f}: the gate ships the prior")

    return stop_when


def _prior_on_val(dataset_dir, device: str, cache: bool) -> dict:
    """score's numbers for the prior alone (B of size none on the analytic base) on the dataset's val frames."""
    from ..data.refraction_frames import RefractionFrames
    from ..device import resolve_device
    from ..eval.rbuffer_metrics import evaluate_split
    from ..models.build import build_generator
    from ..models.generator import GeneratorConfig
    from ..refraction.prior import FramesWithPrior

    manifest = contract.read_manifest(dataset_dir)
    if not contract.frames_of_split(manifest, "val"):
        return {}
    config = GeneratorConfig.for_size("ssnrb", BASE_ONLY_SIZE, bounds=manifest["bounds"], base=CANDIDATE_BASES["prior"],
                                      num_objects=len(manifest.get("opaque_objects", [])))
    frames = FramesWithPrior(RefractionFrames(dataset_dir, "val", cache=cache, manifest=manifest,
                                              glass_as=GLASS_AS_STORED))  # the prior reads peels as they are
    device = resolve_device(device)
    return evaluate_split(build_generator(config).to(device), frames, device=device)


def paired_t(ours: list, theirs: list) -> float | None:
    """The paired t statistic of per-frame values (ours - theirs; negative: ours lower), over the frames both
    score; None with fewer than MIN_PAIRED_FRAMES, or lists of different frames."""
    if not ours or not theirs or len(ours) != len(theirs):
        return None
    differences = [a - b for a, b in zip(ours, theirs) if a is not None and b is not None]
    if len(differences) < MIN_PAIRED_FRAMES:
        return None
    mean = sum(differences) / len(differences)
    variance = sum((d - mean) ** 2 for d in differences) / (len(differences) - 1)
    if variance == 0.0:
        return 0.0 if mean == 0.0 else math.copysign(math.inf, mean)
    return mean / math.sqrt(variance / len(differences))


def choose(candidates: list[dict], tolerance: float = TIE_TOLERANCE, significance: float = SIGNIFICANCE) -> dict:
    """The network-free candidate (CANDIDATE_BASES) with the lowest val albedo L1, unless a trained B beats it by
    more than ``tolerance`` and, where both carry per-frame values (``albedo_l1_frames``), by at least
    ``significance`` standard errors (paired_t): the tie rule weighs weights, not one physics against another
    (ignoring refraction is not "simpler" than the prior; on the tir case a 0.35 % val tie shipped it where the
    test split found it 2.6 % worse). Equal scores go to the first listed."""
    scored = [c for c in candidates if c.get("albedo_l1") is not None]
    if not scored:
        raise SsnrbError("no candidate has a val albedo L1 to compare (does the dataset have a 'val' split?)")
    free = [c for c in scored if c["name"] in CANDIDATE_BASES]
    trained = [c for c in scored if c["name"] not in CANDIDATE_BASES]
    best_trained = min(trained, key=lambda c: c["albedo_l1"]) if trained else None
    if not free:
        return best_trained
    best_free = min(free, key=lambda c: c["albedo_l1"])
    if best_trained is not None and best_trained["albedo_l1"] * (1.0 + tolerance) < best_free["albedo_l1"]:
        t = paired_t(best_trained.get(ALBEDO_FRAMES), best_free.get(ALBEDO_FRAMES))
        if t is None or t <= -significance:
            return best_trained
    return best_free


def gate_run(dataset_dir, run_dir, device: str = "auto", cache: bool = True) -> dict:
    """Score the run's trained B against the network-free candidates on val, write RUN/shipped.json, return it.

    A run whose method no network-free B can stand in for (uv, screen's NDC head on the opaque base, hybrid's
    UV rows) ships its trained B, and the record says so.
    """
    from ..data.refraction_frames import RefractionFrames
    from ..device import resolve_device
    from ..eval.rbuffer_metrics import evaluate_split
    from ..models.checkpoint import load_generator
    from ..refraction.prior import FramesWithPrior
    from .train_generator import write_base_only

    run_dir = Path(run_dir)
    trained = list_checkpoints(run_dir)
    if not trained:
        raise SsnrbError(f"{run_dir}: no trained checkpoint to gate; train first")
    manifest = contract.read_manifest(dataset_dir)
    trained_config = read_checkpoint_config(trained[-1])
    method = trained_config["method"]
    if not contract.frames_of_split(manifest, "val"):  # nothing to compare on: the trained B ships, and it says so
        record = {"shipped": TRAINED_CANDIDATE, "method": method, "split": "val", "frames": 0,
                  "reason": "the dataset has no val frames (frame i is in 'val' when i % 10 == 8; export at least "
                            "9 frames), so nothing was compared and the trained B ships",
                  "candidates": [{"name": TRAINED_CANDIDATE, "size": trained_config["size"],
                                  "base": trained_config["model"].get("base"), "step": trained_config["step"],
                                  "checkpoint": trained[-1].name}]}
        contract.atomic_write_json(run_dir / SHIPPED_NAME, record)
        return record
    device = resolve_device(device)
    model = load_generator(trained[-1], map_location=device)
    # a B that packs its glass, and the network-free candidates, read a peel dataset's peels as they are
    val = RefractionFrames(dataset_dir, "val", cache=cache, manifest=manifest,
                           glass_as=model.config.glass_as)
    with_prior = FramesWithPrior(val)
    candidates = []
    if method in GATED_METHODS:
        for name, base in CANDIDATE_BASES.items():
            summary = write_base_only(dataset_dir, method=method, out_dir=run_dir / CANDIDATES_DIR / name, base=base,
                                      device=str(device), cache=cache, per_frame=PER_FRAME)
            candidates.append({"name": name, "size": BASE_ONLY_SIZE, "base": base, "step": 0,
                               "checkpoint": str(Path(summary["checkpoint"]).relative_to(run_dir)),
                               **{k: (summary["val"] or {}).get(k) for k in SCORED + PER_FRAME_KEYS}})
    metrics = evaluate_split(model, with_prior if model.config.base == "analytic" else val, device=device,
                             per_frame=PER_FRAME)
    candidates.append({"name": TRAINED_CANDIDATE, "size": trained_config["size"], "base": model.config.base,
                       "step": trained_config["step"], "checkpoint": trained[-1].name,
                       **{k: metrics.get(k) for k in SCORED + PER_FRAME_KEYS}})
    shipped = choose(candidates) if len(candidates) > 1 else candidates[-1]
    prior_failures = evaluate_split("analytic", val, device=device).get("offscreen_fraction")
    shipped_model = model if shipped["name"] == TRAINED_CANDIDATE else load_generator(
        run_dir / shipped["checkpoint"], map_location=device)
    frame = write_error_image(shipped_model, with_prior, run_dir / ERROR_IMAGE_NAME, device)
    record = {"shipped": shipped["name"], "method": method, "split": "val", "frames": len(val),
              "chosen_by": f"lowest val albedo_l1; a trained B only where it beats the network-free ones by more "
                           f"than {TIE_TOLERANCE:.1%} and by {SIGNIFICANCE:g} standard errors of its per-frame gain",
              "reason": _reason(shipped, candidates), "prior_failure_share": prior_failures,
              "error_image": {"file": ERROR_IMAGE_NAME, "frame": frame, "white_at_albedo_l1": ERROR_SCALE},
              "candidates": candidates}
    contract.atomic_write_json(run_dir / SHIPPED_NAME, record)
    return record


def error_colours(error, scored, glass, background):
    """(H,W) albedo error, scored / glass masks and an (H,W,3) background -> (H,W,3): black through red and
    yellow to white over [0, ERROR_SCALE] on scored glass, NO_TARGET_COLOUR on the rest of the glass."""
    import numpy as np

    t = np.clip(error / ERROR_SCALE, 0.0, 1.0)[..., None]
    ramp = np.concatenate([np.clip(3 * t, 0, 1), np.clip(3 * t - 1, 0, 1), np.clip(3 * t - 2, 0, 1)], axis=-1)
    image = np.where(glass[..., None], np.array(NO_TARGET_COLOUR), 0.35 * background)
    return np.where(scored[..., None], ramp, image)


def write_error_image(model, frames, path: Path, device) -> int:
    """The model's per-pixel albedo error on the frame with the most glass (the opaque albedo dimmed around
    it) as a PNG; returns the frame's index."""
    import torch

    from ...formats.frames import OPAQUE_INPUT_LAYOUT, layout_slice
    from ...formats.png import write_png
    from ..data.refraction_frames import supervised_mask
    from ..models.generator import TEXTURE_METHODS
    from ..models.inference import generator_output, model_bounds, rbuffer_from_output

    glass_counts = [float(frames.frames.arrays["glass_mask"][i].sum()) for i in range(len(frames))]
    position = int(max(range(len(frames)), key=glass_counts.__getitem__))
    batch = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in frames.batch([position]).items()}
    textures = None
    if model.config.method in TEXTURE_METHODS:  # uv and hybrid look up the objects' own albedo textures
        textures = [t.to(device) for t in frames.object_textures()]
    with torch.no_grad():
        output = generator_output(model, batch).float()
        result = rbuffer_from_output(model.config.method, output, batch, model_bounds(model) or frames.bounds,
                                     textures)
    error = (result["rbuffer_texture"] - batch["target_albedo"]).abs().mean(dim=1)[0].cpu().numpy()
    scored = supervised_mask(batch)[0, 0].cpu().numpy()
    glass = (batch["glass_mask"][0, 0] > 0.5).cpu().numpy()
    albedo = layout_slice(OPAQUE_INPUT_LAYOUT, "albedo")  # the opaque G-buffer's albedo, at the frame's size
    background = batch["opaque"][0, albedo].permute(1, 2, 0).cpu().numpy()
    write_png(path, error_colours(error, scored & glass, glass, background))
    return int(batch["frame_index"][0])


def _reason(shipped: dict, candidates: list[dict]) -> str:
    if len(candidates) == 1:
        return "no network-free candidate exists for this method; the trained B ships"
    others = ", ".join(f"{c['name']} {c['albedo_l1']:.4f}" for c in candidates if c is not shipped
                       and c.get("albedo_l1") is not None)
    reason = f"{shipped['name']} has val albedo L1 {shipped['albedo_l1']:.4f} (against {others})"
    lower = [c for c in candidates if c.get("albedo_l1") is not None and c["name"] not in CANDIDATE_BASES
             and c["albedo_l1"] * (1.0 + TIE_TOLERANCE) < shipped["albedo_l1"]]
    if shipped["name"] in CANDIDATE_BASES and lower:
        t = paired_t(lower[0].get(ALBEDO_FRAMES), shipped.get(ALBEDO_FRAMES))
        reason += (f"; the trained B's lower mean is within its frames' spread (paired t {t:.2f}, a trained B ships "
                   f"at {-SIGNIFICANCE:g} or below)")
    return reason


def clear_gate(run_dir) -> None:
    """Forget a previous gate's choice (before training changes the trained B, so no stale choice survives)."""
    (Path(run_dir) / SHIPPED_NAME).unlink(missing_ok=True)
