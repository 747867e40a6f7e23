"""The Table-1 evaluation: trained runs and references side by side on a dataset's test split.

    python -m ssnrb evaluate RUN... --data DATASET --out REPORT

Each RUN is a renderer run (``ssnrb train-renderer``; its config names the B checkpoint
it was trained with, which is loaded too) or a B run alone (``ssnrb train``: R-buffer
metrics only). Frames: the 'test' split, or 'val' when 'test' is empty (the report says
so). At evaluation R always gets B's *predicted* R-buffer.

Rows (scene x method): every run, plus three references fed through the first
screen-space renderer given (ssnrb, else screen): ``oracle`` (R-buffer from the
ray-traced target, the best any B can do), ``identity`` (the texture at the glass
pixel itself: refraction ignored) and ``analytic`` (the non-learned image-space
refraction prior of ml/refraction/analytic.py; its time is reported as the B stage). Metrics:
ml/eval/image_metrics (L1, SSIM, LPIPS, DISTS, FLIP, T.L1, T.SSIM, T.Amp on display images) and
ml/eval/rbuffer_metrics (R.L1, and R.albedo: L1 of the
R-buffer against the ray-traced refracted albedo, the one reference shared by every
method, where R.L1's reference is the method's own lookup), each a mean over the
frames (T.* over frames with glass in view). Stage times: ms/frame of B, projection +
lookup, and R at batch 1 under torch.inference_mode, median of repeats after warm-up.

REPORT/ gets report.json (everything), table.csv (scene, method, run, metric, value:
one row per number), table.md (Table 1 layout) and figure.png (ground truth, GlassNet,
CrystalNet-UV, SSNRB ... with crops of the glass area, R-buffers and error maps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...errors import SsnrbError
from ...formats import contract
from ..models.checkpoint import checkpoint_kind, load_checkpoint, read_checkpoint_config
from ..data.refraction_frames import RefractionFrames
from .image_metrics import METRIC_NAMES, frame_metrics
from .report import TABLE_COLUMNS, _csv, _figure, _figure_positions, markdown_table
from .perceptual import PerceptualMetrics
from ..image.display import display
from ..models.inference import generator_output, model_bounds, rbuffer_from_output
from .rbuffer_metrics import MaskedMean, rbuffer_metrics
from ..refraction.references import reference_result
from ..models.generator import TEXTURE_METHODS
from ..refraction.analytic import analytic_refraction
from ..refraction.projection import identity, lookup, project_to_ndc
from ..models.renderer import renderer_arguments
from ..device import for_inference, resolve_device, to_device
from .timing import median_ms
from ..data.renderer_frames import RendererFrames
from ..models.inference import truth_rbuffer

METHOD_LABELS = {"glassnet": "GlassNet", "uv": "CrystalNet-UV", "screen": "Screen (NDC)", "ssnrb": "SSNRB",
                 "hybrid": "SSNRB + UV fallback",
                 "oracle": "oracle R-buffer", "identity": "identity R-buffer", "analytic": "analytic prior"}
REPORT_FILES = ("report.json", "table.csv", "table.md", "figure.png")


@dataclass
class Row:
    """One line of the table: a method with the networks (or reference) that produce it."""

    method: str  # ssnrb, screen, uv, glassnet, oracle, identity
    run: str  # run folder name, or the reference's description
    renderer: torch.nn.Module | None = None
    generator: torch.nn.Module | None = None
    reference: str | None = None  # "oracle" / "identity" / "analytic" for the references
    notes: list[str] = field(default_factory=list)
    label: str = ""


# -- loading runs ---------------------------------------------------------------------------------

def _load_run(path, device, manifest: dict) -> Row:
    config = read_checkpoint_config(path)
    kind = checkpoint_kind(config)
    name = Path(config["_path"]).parent.name
    trained_on = (config.get("dataset") or {}).get("content_hash")
    notes = []
    if trained_on != manifest["scene"].get("content_hash"):
        notes.append(f"trained on another dataset (content hash {trained_on})")
    if (config.get("dataset") or {}).get("bounds") not in (None, manifest["bounds"]):
        raise SsnrbError(f"{config['_path']}: trained with scene bounds {config['dataset']['bounds']}, the dataset's "
                         f"are {manifest['bounds']}; inputs would be normalised differently")
    if kind == "generator":
        generator, _, _ = load_checkpoint(config["_path"], kind="generator", map_location=device)
        notes.append("B run only: no renderer, so only R-buffer metrics")
        return Row(config["method"], name, generator=for_inference(generator), notes=notes)
    renderer, _, _ = load_checkpoint(config["_path"], kind="renderer", map_location=device)
    for_inference(renderer)
    generator = None
    b_info = renderer.config.generator
    if renderer.config.method != "glassnet":
        if not b_info:
            raise SsnrbError(f"{config['_path']}: a {renderer.config.method} renderer without a generator in its config")
        b_path = Path(b_info["checkpoint"])
        if not b_path.is_file():  # run folders moved together: B beside R, under its own folder name
            moved = Path(config["_path"]).parent.parent / Path(b_info["run"]).name / b_path.name
            if not moved.is_file():
                raise SsnrbError(f"{config['_path']}: its generator checkpoint {b_path} is gone (nor is it at "
                                 f"{moved}); R can only be evaluated with the B it was trained with")
            b_path = moved
        generator, b_config, _ = load_checkpoint(b_path, kind="generator", map_location=device)
        if b_config["files"]["weights"]["sha256"] != b_info["weights_sha256"]:
            raise SsnrbError(f"{b_path}: not the weights R was trained with (hash differs)")
        for_inference(generator)
        notes.append(f"B: {Path(b_info['run']).name} step {b_info['step']}; R trained on "
                     f"{renderer.config.rbuffer_source} R-buffers")
    return Row(renderer.config.method, name, renderer=renderer, generator=generator, notes=notes)


def _label_rows(rows: list[Row]) -> None:
    counts: dict[str, int] = {}
    for row in rows:
        counts[row.method] = counts.get(row.method, 0) + 1
    for row in rows:
        base = METHOD_LABELS.get(row.method, row.method)
        row.label = f"{base} [{row.run}]" if counts[row.method] > 1 or row.reference else base


# -- one row on one batch -------------------------------------------------------------------------

def rbuffer_result(row: Row, batch: dict, bounds, textures) -> dict | None:
    """dict(rbuffer_texture, valid, ...) of the row for one batch, or None (glassnet)."""
    if row.reference == "oracle":
        result = reference_result("oracle", batch)
        result["rbuffer_texture"] = truth_rbuffer("ssnrb", batch, None)
        return result
    if row.reference == "identity":
        return reference_result("identity", batch)
    if row.reference == "analytic":
        return reference_result("analytic", batch, bounds)
    if row.generator is None:
        return None
    output = generator_output(row.generator, batch).float()
    return rbuffer_from_output(row.method, output, batch, model_bounds(row.generator) or bounds, textures)


def stage_times(row: Row, batch: dict, bounds, textures, repeats: int) -> dict:
    """Median ms/frame of each stage at batch 1 (None where the row has no such stage)."""
    times = {"ms_b": None, "ms_lookup": None, "ms_r": None}
    with torch.inference_mode():
        output = None
        if row.generator is not None:
            times["ms_b"] = median_ms(lambda: generator_output(row.generator, batch), repeats)
            output = generator_output(row.generator, batch).float()
            bounds_b = model_bounds(row.generator) or bounds
            times["ms_lookup"] = median_ms(
                lambda: rbuffer_from_output(row.method, output, batch, bounds_b, textures), repeats)
        elif row.reference == "identity":
            size = batch["glass_mask"].shape[-2:]
            times["ms_lookup"] = median_ms(lambda: identity(batch["screen"], *size), repeats)
        elif row.reference == "analytic":
            prior = analytic_refraction(batch, bounds)
            times["ms_b"] = median_ms(lambda: analytic_refraction(batch, bounds), repeats)
            times["ms_lookup"] = median_ms(
                lambda: lookup(batch["screen"], project_to_ndc(prior["position"], batch["V"], batch["P"])[0]), repeats)
        if row.renderer is not None:
            rbuffer = rbuffer_result(row, batch, bounds, textures)
            arguments = renderer_arguments(row.renderer.config, batch,
                                           rbuffer["rbuffer_texture"] if rbuffer is not None else None)
            times["ms_r"] = median_ms(lambda: row.renderer(**arguments), repeats)
    return times


# -- the evaluation -------------------------------------------------------------------------------

def _finite_or_none(value):
    return value if value is not None and math.isfinite(value) else None


def evaluate(runs: list, dataset_dir, out_dir, device: str = "cpu", timing_repeats: int = 10,
             figure_frames: int = 2, batch_size: int = 4, progress: bool = True) -> dict:
    """Evaluate RUNs on DATASET and write the report files into out_dir; returns the report dict."""
    if not runs:
        raise SsnrbError("name at least one run folder to evaluate")
    device = resolve_device(device)
    out_dir = Path(out_dir)
    manifest = contract.read_manifest(dataset_dir)
    split, split_note = "test", None
    if not contract.frames_of_split(manifest, "test"):
        if not contract.frames_of_split(manifest, "val"):
            raise SsnrbError(f"{dataset_dir}: neither a 'test' nor a 'val' split has finished frames "
                             f"(frame i is test when i % 10 == 9, val when 8); export more frames")
        split, split_note = "val", "the test split is empty: evaluated on the val split instead"

    rows = [_load_run(run, device, manifest) for run in runs]
    need_images = any(row.renderer is not None for row in rows)
    frames = (RendererFrames(dataset_dir, split, manifest=manifest,
                             with_direct=any(r.renderer is not None and r.renderer.config.use_direct for r in rows))
              if need_images else RefractionFrames(dataset_dir, split, manifest=manifest))
    refraction = frames.frames if need_images else frames
    target_key, target_note = "beauty", None  # what R's images are scored against
    if need_images and frames.reference is not None:
        target_key = "reference"
        target_note = (f"each test frame's reference beauty ({frames.reference_spp or 'mixed'} spp, "
                       f"export --reference-spp)")
    elif need_images:
        target_note = (f"the dataset's {manifest['settings']['spp']}-spp beauty (the frames have no reference: "
                       f"export again with --reference-spp to add one)")
    textures = ([t.to(device) for t in refraction.object_textures()]
                if any(row.method in TEXTURE_METHODS for row in rows) else None)
    bounds = refraction.bounds

    # references through the first screen-space renderer (ssnrb preferred)
    screen_space = [row for row in rows if row.renderer is not None and row.method in ("ssnrb", "screen")]
    reference_renderer = min(screen_space, key=lambda r: r.method != "ssnrb") if screen_space else None
    for name in ("oracle", "identity", "analytic"):
        if reference_renderer is not None:
            rows.append(Row(name, f"R of {reference_renderer.run}", renderer=reference_renderer.renderer,
                            reference=name))
        else:
            rows.append(Row(name, "R-buffer only", reference=name,
                            notes=["no ssnrb/screen renderer among the runs: R-buffer metrics only"]))
    _label_rows(rows)
    perceptual = PerceptualMetrics(device)

    per_frame: dict[str, dict[str, list[float]]] = {row.label: {} for row in rows}
    rbuffer_accumulators: dict[str, dict[str, MaskedMean]] = {row.label: {} for row in rows}
    problems: dict[str, list[str]] = {row.label: [] for row in rows}
    glass_frames = 0
    figure_data = {}
    figure_positions = _figure_positions(refraction, figure_frames)
    from tqdm import tqdm

    with torch.inference_mode():
        for start in tqdm(range(0, len(frames), batch_size), disable=not progress, desc=f"evaluate ({split})"):
            positions = list(range(start, min(start + batch_size, len(frames))))
            batch = to_device(frames.batch(positions), device)
            glass_frames += int((batch["glass_mask"].flatten(1).amax(1) > 0.5).sum())
            for row in rows:
                rbuffer = rbuffer_result(row, batch, bounds, textures)
                if rbuffer is not None:
                    rbuffer_metrics(row.reference or row.method, rbuffer, batch, rbuffer_accumulators[row.label],
                                    textures, bounds)
                if row.renderer is None:
                    continue
                arguments = renderer_arguments(row.renderer.config, batch,
                                               rbuffer["rbuffer_texture"] if rbuffer is not None else None)
                images = row.renderer(**arguments).double().cpu()
                for i, position in enumerate(positions):
                    if not torch.isfinite(images[i]).all():
                        problems[row.label].append(f"frame {refraction.frame_indices[position]}: R output holds "
                                                   f"NaN/inf; left out of the means")
                        continue
                    values = frame_metrics(batch[target_key][i].double().cpu(), images[i], batch["glass_mask"][i].cpu(),
                                           perceptual)
                    for name, value in values.items():
                        if value is not None:
                            per_frame[row.label].setdefault(name, []).append(value)
                    if position in figure_positions:
                        figure_data.setdefault(position, {})[row.label] = {
                            "image": display(images[i]).numpy(),
                            "rbuffer": (rbuffer["rbuffer_texture"][i].double().cpu().numpy()
                                        if rbuffer is not None else None)}
            for i, position in enumerate(positions):
                if need_images and position in figure_positions:
                    figure_data.setdefault(position, {})["_truth"] = {
                        "image": display(batch[target_key][i].double().cpu()).numpy(),
                        "rbuffer": truth_rbuffer("ssnrb", {k: v[i:i + 1] for k, v in batch.items()},
                                                 None)[0].double().cpu().numpy(),
                        "mask": batch["glass_mask"][i, 0].cpu().numpy()}

        timing_batch = to_device(frames.batch([figure_positions[0] if figure_positions else 0]), device)
        timings = {row.label: stage_times(row, timing_batch, bounds, textures, timing_repeats) for row in rows}

    results = []
    for row in rows:
        metrics, counts = {}, {}
        for name in METRIC_NAMES:
            values = per_frame[row.label].get(name, [])
            metrics[name] = _finite_or_none(float(np.mean(values))) if values else None
            counts[name] = len(values)
        rbuffer_values = {name: _finite_or_none(acc.value()) for name, acc in rbuffer_accumulators[row.label].items()}
        metrics["r_l1"] = rbuffer_values.get("r_l1")
        metrics["r_albedo_l1"] = rbuffer_values.get("albedo_l1")
        why = {}
        for name, _, _ in TABLE_COLUMNS:
            if metrics.get(name) is not None:
                continue
            if name in ("lpips", "dists"):
                why[name] = perceptual.status[name]
            elif name.startswith("r_"):
                why[name] = "no R-buffer (glassnet)" if row.method == "glassnet" else "no valid glass pixel"
            elif row.renderer is None:
                why[name] = "no renderer for this row"
            elif name.startswith("t_"):
                why[name] = "no frame shows glass"
            else:
                why[name] = "no finite frame"
        results.append({"scene": manifest["scene"].get("name"), "method": row.method, "label": row.label,
                        "run": row.run, "metrics": metrics, "frames_counted": counts,
                        "rbuffer_metrics": rbuffer_values, "timing_ms": timings[row.label],
                        "why_missing": why, "notes": row.notes + problems[row.label]})

    report = {
        "dataset": str(dataset_dir), "scene": manifest["scene"], "split": split, "split_note": split_note,
        "image_target": target_note,
        "frames": len(frames), "frames_with_glass": glass_frames,
        "resolution": manifest["settings"]["resolution"], "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "display_transform": "sRGB(x / (1 + x)) of linear radiance x >= 0 (ml/image/display.display)",
        "perceptual": perceptual.status, "timing": {"batch": 1, "repeats": timing_repeats, "statistic": "median",
                                                    "mode": "torch.inference_mode, warm"},
        "rows": results,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out_dir / "report.json", report)
    contract.atomic_write_text(out_dir / "table.csv", _csv(report))
    contract.atomic_write_text(out_dir / "table.md", markdown_table(report))
    _figure(out_dir / "figure.png", figure_data, rows, refraction, figure_positions)
    report["files"] = {name: str(out_dir / name) for name in REPORT_FILES}
    return report


# -- report files ----------------------------------------------------------------------------------


