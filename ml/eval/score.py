"""One scoring command for users and benchmarks: trained B runs and reference methods on any dataset.

    python -m ssnrb score DATASET [RUN ...] [--method analytic|identity|oracle ...] [--split test]
                          [--json FILE]

For each run (an ``ssnrb train`` folder or checkpoint) and each reference method it prints
R.L1 and the L1 against the ray-traced refracted albedo (ml/eval/rbuffer_metrics.py, on supervised glass
pixels), the share of glass pixels each failure reason covers, and ms per frame (the method
+ projection + lookup at batch 1, median of warm repeats). The metrics come from
``rbuffer_metrics``, the one implementation evaluate and the benches use.

Any exported dataset works, including one a run was not trained on: the mismatch is stated
(another scene's content hash, another scene box: the inputs are then re-normalised into the
run's box), never refused. The dataset is only read (no cache is written into it).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ...errors import SsnrbError
from ...formats import contract
from ..refraction.analytic import REASON_NAMES, REASON_NO_HIT, REASON_OFF_SCREEN, REASON_OK
from ..models.checkpoint import checkpoint_kind, load_checkpoint, read_checkpoint_config
from ...formats.frames import (GLASS_AS_OBJECTS, GLASS_AS_STORED, GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT, SceneBounds,
                               layout_slice)
from ..data.refraction_frames import RefractionFrames
from ..device import for_inference
from .timing import median_ms
from ..models.inference import generator_output, model_bounds, rbuffer_from_output
from ..data.refraction_frames import supervised_mask
from .rbuffer_metrics import rbuffer_metrics
from ..refraction.references import reference_result

SCORE_METHODS = ("analytic", "identity", "oracle")
TIMING_REPEATS = 5


class ScoredSource:
    """One row: a reference method by name, or a trained B with what is known about its fit."""

    def __init__(self, name: str, method: str, model=None, notes=None):
        self.name, self.method, self.model, self.notes = name, method, model, list(notes or [])
        self.input_box = None  # the run's box where it differs from the dataset's


def load_scored_run(path, manifest: dict, device) -> ScoredSource:
    """A trained B run (a folder or checkpoint) as score's row, with a note where it was trained on another dataset;
    SsnrbError for anything that is not a B checkpoint."""
    config = read_checkpoint_config(path)  # SsnrbError for anything that is not an SSNRB checkpoint
    kind = checkpoint_kind(config)
    if kind != "generator":
        raise SsnrbError(f"{config['_path']}: a {kind} run; score takes R-buffer generator (B) runs from "
                         f"`ssnrb train` (a renderer's config names the B it was trained with)")
    model, _, _ = load_checkpoint(config["_path"], kind="generator", map_location=device)
    name = Path(path).name if Path(path).is_dir() else Path(config["_path"]).parent.name  # the run, not its candidate
    source = ScoredSource(name, model.config.method, for_inference(model))
    trained_on = (config.get("dataset") or {}).get("content_hash")
    if trained_on != manifest["scene"].get("content_hash"):
        source.notes.append(f"trained on another dataset (content hash {trained_on}, this one "
                            f"{manifest['scene'].get('content_hash')})")
    box = model_bounds(model)
    if box is not None and (list(box.low), list(box.high)) != (manifest["bounds"]["min"], manifest["bounds"]["max"]):
        source.input_box = box
        source.notes.append(f"trained in scene box {list(box.low)}..{list(box.high)}, the dataset's is "
                            f"{manifest['bounds']['min']}..{manifest['bounds']['max']}: inputs re-normalised "
                            f"into the run's box")
    if model.config.method in ("uv", "hybrid") and model.config.num_objects != len(manifest["opaque_objects"]):
        source.notes.append(f"predicts {model.config.num_objects} object classes, the dataset has "
                            f"{len(manifest['opaque_objects'])}: UV lookups of other classes read black")
    return source


def _renormalised(batch: dict, dataset_box: SceneBounds, run_box: SceneBounds) -> dict:
    """B's inputs with positions re-expressed in the run's scene box (coverage-masked as in training)."""
    opaque, glass = batch["opaque"].clone(), batch["glass"].clone()
    coverage = opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")]
    position = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
    opaque[:, position] = run_box.normalise(dataset_box.denormalise(opaque[:, position])) * coverage
    glass_coverage = glass[:, :, layout_slice(GLASS_INPUT_LAYOUT, "coverage")]
    for name in ("front.position", "back.position"):
        part = layout_slice(GLASS_INPUT_LAYOUT, name)
        glass[:, :, part] = run_box.normalise(dataset_box.denormalise(glass[:, :, part])) * glass_coverage
    return {**batch, "opaque": opaque, "glass": glass}


def scored_result(source: ScoredSource, batch: dict, bounds: SceneBounds, textures) -> dict:
    """The row's R-buffer result on one batch (rbuffer_from_output's dict), as score scores it."""
    if source.model is None:
        return reference_result(source.method, batch, bounds, textures)
    inputs = _renormalised(batch, bounds, source.input_box) if source.input_box is not None else batch
    output = generator_output(source.model, inputs).float()
    return rbuffer_from_output(source.method, output, batch, model_bounds(source.model) or bounds, textures)


def _reasons(source: ScoredSource, result: dict, batch: dict) -> torch.Tensor:
    """(B,1,H,W) failure reason per pixel in the analytic prior's codes (ml/refraction/analytic.py).

    The prior reports its own; a network or identity fails only by a lookup outside the screen
    (or, for uv, by predicting the background: no hit); the oracle fails where the traced path
    found no opaque point (the export does not say why: escaped, TIR or bounce limit, all
    counted as no hit) or where that point is off-screen.
    """
    if "reason" in result:
        return result["reason"]
    glass = batch["glass_mask"] > 0.5
    reasons = torch.where(result["valid"] | ~glass, REASON_OK, REASON_OFF_SCREEN)
    if source.method == "uv":
        reasons = torch.where(result["valid"] | ~glass, REASON_OK, REASON_NO_HIT)
    if source.method == "oracle":
        reasons = torch.where(batch["target_valid"] > 0.5, reasons, REASON_NO_HIT)
    return reasons.to(torch.int64)


def _ms_per_frame(source: ScoredSource, batch: dict, bounds, textures, repeats: int) -> float:
    """Median ms of the method + projection + lookup on one frame (batch 1), warm."""
    return median_ms(lambda: scored_result(source, batch, bounds, textures), repeats, warmup=1)


def _finite(value):
    return value if value is not None and math.isfinite(value) else None


def score(dataset_dir, runs=(), methods=None, split: str = "test", device: str = "cpu", batch_size: int = 8,
          timing_repeats: int = TIMING_REPEATS) -> dict:
    """Score runs and reference methods on DATASET's ``split``; returns the result dict (see format_scores)."""
    methods = list(SCORE_METHODS) if methods is None else list(methods)
    unknown = [m for m in methods if m not in SCORE_METHODS]
    if unknown:
        raise SsnrbError(f"unknown method {unknown[0]!r}: choose from {', '.join(SCORE_METHODS)}")
    device = torch.device(device)
    manifest = contract.read_manifest(dataset_dir)
    if split not in ("train", "val", "test"):
        raise SsnrbError(f"unknown split {split!r}: choose train, val or test")
    sources = [load_scored_run(run, manifest, device) for run in runs] + [ScoredSource(m, m) for m in methods]
    # a peel dataset's peels as they are, unless a B runs its per-layer net once per glass object
    peels = all(source.model is None or source.model.config.reads_depth_peels for source in sources)
    frames = RefractionFrames(dataset_dir, split, cache=False, manifest=manifest,  # reads only
                              glass_as=GLASS_AS_STORED if peels else GLASS_AS_OBJECTS)
    seen: dict[str, int] = {}
    for source in sources:  # two runs of one name (a run folder and one of its checkpoints) keep apart
        seen[source.name] = seen.get(source.name, 0) + 1
        if seen[source.name] > 1:
            source.name = f"{source.name} ({seen[source.name]})"
    textures = None
    if any(s.method in ("uv", "hybrid") for s in sources):
        textures = [t.to(device) for t in frames.object_textures()]
    accumulators = {s.name: {} for s in sources}
    reason_counts = {s.name: torch.zeros(len(REASON_NAMES), dtype=torch.float64) for s in sources}
    glass_pixels, supervised_pixels = 0, 0
    with torch.inference_mode():
        for start in range(0, len(frames), batch_size):
            batch = frames.batch(range(start, min(start + batch_size, len(frames))))
            batch = {k: v.to(device) for k, v in batch.items()}
            glass = batch["glass_mask"] > 0.5
            glass_pixels += int(glass.sum())
            supervised_pixels += int(supervised_mask(batch).sum())
            for source in sources:
                result = scored_result(source, batch, frames.bounds, textures)
                rbuffer_metrics(source.method, result, batch, accumulators[source.name], textures, frames.bounds)
                reasons = _reasons(source, result, batch)[glass]
                reason_counts[source.name] += torch.bincount(reasons.cpu(), minlength=len(REASON_NAMES))[
                    :len(REASON_NAMES)].double()
        timing_batch = {k: v.to(device) for k, v in frames.batch([0]).items()}
        timings = {s.name: _ms_per_frame(s, timing_batch, frames.bounds, textures, timing_repeats) for s in sources}

    rows = []
    for source in sources:
        values = {name: _finite(acc.value()) for name, acc in accumulators[source.name].items()}
        counts = reason_counts[source.name]
        rows.append({
            "name": source.name, "kind": "reference" if source.model is None else "run", "method": source.method,
            "r_l1": values.get("r_l1"), "albedo_l1": values.get("albedo_l1"),
            "reasons": ({REASON_NAMES[code]: float(counts[code] / glass_pixels) for code in REASON_NAMES}
                        if glass_pixels else None),
            "ms_per_frame": timings[source.name], "notes": source.notes,
            "metrics": values,
        })
    empty = None
    if not glass_pixels:
        empty = f"no glass pixel in the {split!r} split's {len(frames)} frames: nothing to score"
    elif not supervised_pixels:
        empty = (f"no glass pixel of the {split!r} split has a valid ray-traced target: R.L1 and albedo L1 "
                 f"are undefined")
    return {"dataset": str(dataset_dir), "scene": manifest["scene"].get("name"), "split": split,
            "frames": len(frames), "resolution": manifest["settings"]["resolution"], "glass_pixels": glass_pixels,
            "supervised_pixels": supervised_pixels, "empty": empty, "device": str(device),
            "torch_threads": torch.get_num_threads(),
            "timing": {"batch": 1, "repeats": timing_repeats, "statistic": "median", "mode": "torch.inference_mode"},
            "rows": rows}


def _number(value, digits=4):
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_scores(result: dict) -> str:
    reasons = list(REASON_NAMES.values())
    header = ["method", "R.L1", "albedo L1"] + [f"{r} %" for r in reasons] + ["ms/frame"]
    lines = [f"{result['dataset']} ({result['scene']}), split {result['split']}: {result['frames']} frames at "
             f"{result['resolution']}², {result['glass_pixels']} glass pixels, {result['supervised_pixels']} with a "
             f"valid traced target"]
    if result["empty"]:
        lines.append(result["empty"])
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in result["rows"]:
        shares = row["reasons"] or {}
        cells = [row["name"] if row["kind"] == "reference" else f"{row['name']} ({row['method']})",
                 _number(row["r_l1"]), _number(row["albedo_l1"])]
        cells += [_number(100.0 * shares[r], 1) if r in shares else "n/a" for r in reasons]
        cells.append(_number(row["ms_per_frame"], 2))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append(f"ms/frame: the method + projection + lookup at batch 1 on {result['device']} "
                 f"({result['torch_threads']} torch threads), median of {result['timing']['repeats']} warm runs")
    for row in result["rows"]:
        for note in row["notes"]:
            lines.append(f"{row['name']}: {note}")
    return "\n".join(lines)
