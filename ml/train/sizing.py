"""Models sized to the scene: ``python -m ssnrb train DATASET --size auto``.

Train a ladder of B's widths and depths with the same budget, measure each rung (validation
R.L1, parameters, FLOPs, ms per frame), and keep the *smallest* rung whose validation R.L1
is within ``TOLERANCE`` (5 %) of the best rung's. The chosen rung's last checkpoint and log
become the run folder's own, so ``--size auto`` leaves a normal run folder (inference,
evaluation and ``--resume`` see one model) plus:

    RUN/ladder.json      every rung's numbers and the choice
    RUN/ladder/<rung>/   each rung's own run folder (checkpoints, log)

Glass-layer slots need no sizing: B sums over however many glass layers the dataset has
(one per glass object), so every rung serves the scene's glass objects as they are.

FLOPs are counted, not estimated: forward hooks on every ``nn.Conv2d`` (the network is all
convolutions; ReLU, pooling and upsampling are a few per cent of the work and are left
out), 2 FLOPs per multiply-add, plus the bias adds, for one frame at the dataset's
resolution and glass-layer count. ms per frame: median of repeated batch-1 forward passes,
warm, in this process, on the training device.
"""

from __future__ import annotations

import json
import shutil
import statistics
import time
from pathlib import Path

import torch
import torch.nn as nn

from ...errors import SsnrbError
from ...formats import contract

# the rungs, smallest first: none (B without a network, the prior alone), then fixed sizes (models.SIZES), so
# a rung's checkpoint reads as an ordinary none/xs/s/m run.
DEFAULT_LADDER = ("none", "xs", "s", "m")
TOLERANCE = 0.05
LADDER_FILE = "ladder.json"
LADDER_DIR = "ladder"


def conv_flops(model: nn.Module, *inputs: torch.Tensor, **keyword_inputs: torch.Tensor) -> int:
    """FLOPs of one forward pass over all Conv2d layers (2 per multiply-add + bias adds)."""
    total = 0

    def hook(module: nn.Conv2d, args, output):
        nonlocal total
        kernel = module.kernel_size[0] * module.kernel_size[1] * (module.in_channels // module.groups)
        total += output.numel() * (2 * kernel + (1 if module.bias is not None else 0))

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.no_grad():
            model(*inputs, **keyword_inputs)
    finally:
        for handle in handles:
            handle.remove()
    return int(total)


def model_device(model: nn.Module) -> torch.device:
    """Where the model's parameters are (the CPU for B without a network)."""
    parameter = next(model.parameters(), None)
    return parameter.device if parameter is not None else torch.device("cpu")


def ms_per_frame(model: nn.Module, *inputs: torch.Tensor, repeats: int = 10, warmup: int = 2) -> float:
    """Median wall time of one forward pass (batch as given, normally 1), in milliseconds."""
    was_training = model.training
    model.eval()
    device = model_device(model)
    times = []
    try:
        with torch.no_grad():
            for attempt in range(warmup + repeats):
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                start = time.perf_counter()
                model(*inputs)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                if attempt >= warmup:
                    times.append((time.perf_counter() - start) * 1000.0)
    finally:
        model.train(was_training)
    return statistics.median(times)


def measure_model(model: nn.Module, frame: dict, repeats: int = 10) -> dict:
    """Parameters, conv FLOPs and ms per frame of B on one frame (tensors without batch axis)."""
    from ..models.blocks import parameter_count

    device = model_device(model)
    batch = {k: (v[None].to(device) if isinstance(v, torch.Tensor) and v.ndim > 0 else v) for k, v in frame.items()}
    from ..models.inference import generator_arguments

    inputs = generator_arguments(model, batch)  # timed: the network alone (the prior is the analytic row's time)
    opaque, glass = inputs[0], inputs[1]
    return {"parameters": parameter_count(model), "flops": conv_flops(model, *inputs),
            "ms_per_frame": round(ms_per_frame(model, *inputs, repeats=repeats), 3),
            "resolution": list(opaque.shape[-2:]), "glass_layers": int(glass.shape[1])}


def choose_rung(rungs: list[dict], tolerance: float = TOLERANCE) -> dict:
    """The smallest rung (by parameters) whose val R.L1 <= (1 + tolerance) x the best one's."""
    scored = [r for r in rungs if r.get("val_r_l1") is not None]
    if not scored:
        raise SsnrbError("no rung of the size ladder has a validation R.L1 (does the dataset have a 'val' split?)")
    best = min(r["val_r_l1"] for r in scored)
    eligible = [r for r in scored if r["val_r_l1"] <= best * (1.0 + tolerance)]
    return min(eligible, key=lambda r: r["parameters"])


def _train_seconds(run_dir: Path) -> float | None:
    """Training time from the rung's log (a resumed, finished rung keeps its first run's time)."""
    from ...formats.run_folder import read_log

    entries = [e for e in read_log(run_dir) if e.get("split") == "train" and "seconds" in e]
    return entries[-1]["seconds"] if entries else None


def _copy_checkpoint(json_path: Path, out_dir: Path) -> Path:
    """Copy a checkpoint (JSON last, as the checkpoint module writes it) into out_dir."""
    config = json.loads(json_path.read_text(encoding="utf-8"))
    for entry in config["files"].values():
        shutil.copyfile(json_path.parent / entry["name"], out_dir / entry["name"])
    target = out_dir / json_path.name
    contract.atomic_write_text(target, json_path.read_text(encoding="utf-8"))
    return target


def train_auto(dataset_dir, method: str = "ssnrb", steps: int | None = None, minutes: float | None = None,
               out_dir="run", resume: bool = False, ladder=DEFAULT_LADDER, tolerance: float = TOLERANCE,
               progress: bool = True, **train_kwargs) -> dict:
    """Train every rung of ``ladder`` with the same budget and keep the smallest good one.

    A step budget applies to each rung; a time budget is split evenly between the rungs
    (equal compute, so a bigger rung gets fewer steps). Returns train()'s summary for the
    chosen rung, with ``ladder`` (the rungs' numbers) and ``size`` = the chosen rung.
    """
    from ..models.checkpoint import list_checkpoints, load_generator
    from ..data.refraction_frames import RefractionFrames
    from ..models.generator import SIZES
    from ...vocabulary import BASE_ONLY_SIZE
    from ...formats.run_folder import LOG_NAME
    from ..device import resolve_device
    from ...formats.frames import GLASS_AS_OBJECTS, GLASS_AS_STORED
    from .train_generator import glass_slots_for, train

    unknown = [name for name in ladder if name not in SIZES and name != BASE_ONLY_SIZE]
    if unknown or not ladder:
        raise SsnrbError(f"size ladder {list(ladder)!r}: each rung must be one of {BASE_ONLY_SIZE}, "
                         f"{', '.join(SIZES)}")
    out_dir = Path(out_dir)
    started = [name for name in ladder if list_checkpoints(out_dir / LADDER_DIR / name)]
    if (list_checkpoints(out_dir) or started) and not resume:
        raise SsnrbError(f"{out_dir} already holds checkpoints (of the size ladder: {', '.join(started) or 'none'}); "
                         f"pass --resume to continue it or choose another --out")
    if not contract.frames_of_split(contract.read_manifest(dataset_dir), "val"):
        raise SsnrbError(f"{dataset_dir}: --size auto compares the rungs on the 'val' split, which has no frames "
                         f"(frame i is in 'val' when i % 10 == 8); export at least 9 frames")
    per_rung_minutes = None if minutes is None else minutes / len(ladder)
    device = resolve_device(train_kwargs.get("device", "auto"))
    manifest = contract.read_manifest(dataset_dir)
    # every rung packs its glass or none does (train's glass_layers), and a rung of size none reads no glass layer
    packs = glass_slots_for(train_kwargs.get("glass_layers", "auto"), len(manifest["glass"]))
    val_frames = RefractionFrames(dataset_dir, "val", cache=train_kwargs.get("cache", True), manifest=manifest,
                                  glass_as=GLASS_AS_STORED if packs else GLASS_AS_OBJECTS)
    rungs, summaries = [], {}
    for name in ladder:
        rung_dir = out_dir / LADDER_DIR / name
        summary = train(dataset_dir, method=method, size=name, steps=steps, minutes=per_rung_minutes,
                        out_dir=rung_dir, resume=resume, progress=progress, **train_kwargs)
        model = load_generator(rung_dir, map_location=device)  # timed on the device it trained on
        val = summary["val"]
        if val is None:  # a resumed rung that had nothing left to train: measure its checkpoint
            from ..eval.rbuffer_metrics import evaluate_split

            val = evaluate_split(model, val_frames, device=device)
        width, depth = SIZES.get(name, (0, 0))
        rungs.append({"size": name, "width": width, "depth": depth, "steps": summary["step"],
                      "train_seconds": _train_seconds(rung_dir), "val_r_l1": val.get("r_l1"),
                      "val_albedo_l1": val.get("albedo_l1"), **measure_model(model, val_frames[0]),
                      "checkpoint": str(Path(summary["checkpoint"]).relative_to(out_dir))})
        summaries[name] = summary
    chosen = choose_rung(rungs, tolerance)
    best = min(r["val_r_l1"] for r in rungs if r["val_r_l1"] is not None)
    for rung in rungs:
        rung["chosen"] = rung is chosen
        rung["vs_best"] = round(rung["val_r_l1"] / best - 1.0, 4) if rung["val_r_l1"] is not None else None
    largest = max(rungs, key=lambda r: r["parameters"])

    # the chosen rung becomes the run's own checkpoint and log
    out_dir.mkdir(parents=True, exist_ok=True)
    chosen_dir = out_dir / LADDER_DIR / chosen["size"]
    for old in list_checkpoints(out_dir):  # a re-run may choose another rung
        config = json.loads(old.read_text(encoding="utf-8"))
        old.unlink()
        for entry in config.get("files", {}).values():
            (out_dir / entry["name"]).unlink(missing_ok=True)
    checkpoint = _copy_checkpoint(list_checkpoints(chosen_dir)[-1], out_dir)
    shutil.copyfile(chosen_dir / LOG_NAME, out_dir / LOG_NAME)
    record = {"method": method, "dataset": str(dataset_dir), "tolerance": tolerance,
              "budget": {"steps_per_rung": steps, "minutes_per_rung": per_rung_minutes},
              "device": summaries[chosen["size"]]["device"], "torch_threads": torch.get_num_threads(),
              "chosen": chosen["size"], "best_val_r_l1": best,
              "speedup_vs_largest": (round(largest["ms_per_frame"] / chosen["ms_per_frame"], 2)
                                     if chosen["ms_per_frame"] else None),
              "flops_ratio_vs_largest": round(largest["flops"] / chosen["flops"], 2) if chosen["flops"] else None,
              "rungs": rungs}
    contract.atomic_write_json(out_dir / LADDER_FILE, record)
    return {**summaries[chosen["size"]], "checkpoint": str(checkpoint), "log": str(out_dir / LOG_NAME),
            "size": chosen["size"], "ladder": record}
