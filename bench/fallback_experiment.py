"""Beyond the paper: the hybrid UV fallback measured on the off-screen and occlusion cases.

    python -m ssnrb.bench.fallback_experiment --work /tmp/wD --steps 300 --out bench/results

For each case dataset (ssnrb_addon/scenes/failure_cases.py's ``offscreen`` and ``occluded`` scenes,
exported small; optionally the bunny draft dataset) it trains ``ssnrb``, ``hybrid`` and
``uv`` with equal budgets (same size, steps, batch, learning rate, seed; plus hybrid at
other world-term weights, losses.py), then scores every run and the references on the
held-out frames, overall and on the strata of ml/refraction/strata.py:

- ``offscreen``: the ray-traced target lies outside the view;
- ``occluded``: it projects into the view but a nearer opaque surface hides it;
- ``visible``: the other supervised pixels (where a fallback is a false alarm).

Columns: ``albedo_l1`` (L1 against the ray-traced albedo, the reference shared by all
methods: the one to compare methods with), ``r_l1`` (each method against its own lookup of
the ground truth, metrics.py), ``fallback_fraction`` (hybrid: share of pixels that used
the UV lookup). ``gain`` is hybrid's relative albedo-L1 reduction over ssnrb per stratum.
``tolerance_sweep`` scores the occlusion test's relative depth tolerance (fallback.py)
with the ray-traced target as the prediction (``hybrid_oracle``: the test alone) and with
the trained hybrid. Writes OUT/fallback.json.

Crop training is measured by ``--crop-study`` on the bunny draft
dataset: ssnrb/s trained on full 64x64 frames against 32x32 crops around glass, with the
same steps and with the same wall time; writes OUT/crop_training.json.

Runs are children (``ssnrb train``, one torch thread each, bench/workspace.py) and are
resumed when they exist, so a second call only re-scores.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from .workspace import TrainJob, Workspace

CASES = ("offscreen", "occluded")
STRATA = ("all", "offscreen", "occluded", "visible")
TOLERANCES = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
HYBRID_WORLD_WEIGHTS = (0.1, 0.5, 1.0)
SCORE_SPLITS = ("val", "test")


def case_dataset(work: Workspace, case: str, resolution: int, frames: int) -> Path:
    from ..ssnrb_addon.scenes.failure_cases import build_case_scene

    blend = work.scene(name=case, builder=lambda path: build_case_scene(case, path))
    return work.dataset(blend, f"{case}_{resolution}px_{frames}f", frames=frames, res=resolution, no_beauty=True)


def run_name(method: str, size: str, world_weight: float | None = None, crop: int | None = None,
             steps: int | None = None) -> str:
    name = f"{method}_{size}"
    if world_weight is not None:
        name += f"_ww{world_weight:g}"
    if crop is not None:
        name += f"_crop{crop}"
    if steps is not None:
        name += f"_{steps}steps"
    return name


def fallback_jobs(dataset: Path, runs: Path, size: str, steps: int, seed: int, batch_size: int, lr: float) -> dict:
    """name -> TrainJob: ssnrb, uv, and hybrid at each world weight (equal budgets)."""
    common = dict(steps=steps, seed=seed, batch_size=batch_size, lr=lr)
    jobs = {run_name("ssnrb", size): TrainJob(dataset, runs / run_name("ssnrb", size), "ssnrb", size, **common),
            run_name("uv", size): TrainJob(dataset, runs / run_name("uv", size), "uv", size, **common)}
    for weight in HYBRID_WORLD_WEIGHTS:
        name = run_name("hybrid", size, weight)
        jobs[name] = TrainJob(dataset, runs / name, "hybrid", size, extra=("--world-weight", weight), **common)
    return jobs


# -- scoring ---------------------------------------------------------------------------------

def _strata(batch: dict, bounds) -> dict:
    from ..ml.refraction.strata import strata_masks

    masks = strata_masks(batch, bounds)
    return {"all": masks["supervised"], "offscreen": masks["offscreen"], "occluded": masks["occluded"],
            "visible": masks["supervised"] & ~masks["offscreen"] & ~masks["occluded"]}


def _result(source, batch: dict, bounds, textures, tolerance: float | None):
    """rbuffer_from_output's result for a model or a reference name; hybrid lookups at ``tolerance``."""
    from ..ml.refraction.fallback import DEFAULT_TOLERANCE, hybrid_rbuffer
    from ..ml.models.inference import generator_output, rbuffer_from_output
    from ..ml.refraction.references import reference_result

    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    glass = batch["glass_mask"] > 0.5
    if isinstance(source, str):
        if source != "hybrid_oracle":
            return reference_result(source, batch, bounds, textures)
        hybrid = hybrid_rbuffer(batch["target_position"], batch["target_uv"], batch["target_object_index"], batch,
                                bounds, textures, tolerance)
        return {"rbuffer_texture": hybrid["texture"] * glass, "valid": glass, "fallback": hybrid["fallback"] & glass}
    output = generator_output(source, batch).float()
    result = rbuffer_from_output(source.config.method, output, batch, bounds, textures)
    if source.config.method == "hybrid" and tolerance != DEFAULT_TOLERANCE:
        uv, index = output[:, 3:5], output[:, 5:].argmax(dim=1, keepdim=True)
        hybrid = hybrid_rbuffer(result["coordinates"], uv, index, batch, bounds, textures, tolerance)
        result.update(rbuffer_texture=hybrid["texture"] * glass, fallback=hybrid["fallback"] & glass)
    return result


def score(source, frames, tolerance: float | None = None, batch_size: int = 8) -> dict:
    """stratum -> metrics (+ ``pixels``) of a trained generator or a reference on a RefractionFrames."""
    import torch

    from ..ml.models.inference import model_bounds
    from ..ml.eval.rbuffer_metrics import rbuffer_metrics

    method = source if isinstance(source, str) else source.config.method
    bounds = frames.bounds if isinstance(source, str) else (model_bounds(source) or frames.bounds)
    textures = frames.object_textures()
    accumulators = {stratum: {} for stratum in STRATA}
    pixels = {stratum: 0 for stratum in STRATA}
    if not isinstance(source, str):
        source.eval()
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            batch = frames.batch(range(start, min(start + batch_size, len(frames))))
            result = _result(source, batch, bounds, textures, tolerance)
            for stratum, mask in _strata(batch, bounds).items():
                pixels[stratum] += int(mask.sum())
                rbuffer_metrics(method, result, batch, accumulators[stratum], textures, bounds, where=mask)
    return {stratum: {"pixels": pixels[stratum],
                      **{name: (round(a.value(), 5) if a.value() is not None else None)
                         for name, a in accumulators[stratum].items()}}
            for stratum in STRATA}


# a stratum with fewer pixels gets no gain (a relative change of a few pixels' error is noise)
GAIN_MIN_PIXELS = 50


def _gain(before_row: dict, after_row: dict) -> dict:
    """Relative albedo-L1 reduction of ``after`` over ``before`` per stratum (None below GAIN_MIN_PIXELS)."""
    gain = {}
    for stratum in STRATA:
        before, after = before_row[stratum].get("albedo_l1"), after_row[stratum].get("albedo_l1")
        enough = before_row[stratum]["pixels"] >= GAIN_MIN_PIXELS
        gain[stratum] = round((before - after) / before, 4) if enough and before and after is not None else None
    return gain


def _train_seconds(run_dir: Path) -> float | None:
    from ..formats.run_folder import read_log

    entries = [e for e in read_log(run_dir) if e.get("split") == "train" and "seconds" in e]
    return entries[-1]["seconds"] if entries else None


def score_case(dataset: Path, runs: dict, size: str) -> dict:
    """Every run and reference on the 'val' and 'test' splits; choose hybrid's world weight on 'val'."""
    from ..ml.models.checkpoint import load_generator
    from ..ml.data.refraction_frames import RefractionFrames

    models = {name: load_generator(job.out) for name, job in runs.items()}
    sources = {"oracle": "oracle", "identity": "identity", "hybrid_oracle": "hybrid_oracle", **models}
    splits = {}
    for split in SCORE_SPLITS:
        frames = RefractionFrames(dataset, split)
        splits[split] = {"frames": len(frames), "rows": {name: score(source, frames) for name, source in sources.items()}}
    hybrid_names = [run_name("hybrid", size, w) for w in HYBRID_WORLD_WEIGHTS]
    chosen = min(hybrid_names, key=lambda n: splits["val"]["rows"][n]["all"]["albedo_l1"])
    test = splits["test"]["rows"]
    frames = RefractionFrames(dataset, "test")
    sweep = {"hybrid_oracle": {}, chosen: {}}
    for tolerance in TOLERANCES:
        sweep["hybrid_oracle"][f"{tolerance:g}"] = _sweep_row(score("hybrid_oracle", frames, tolerance))
        sweep[chosen][f"{tolerance:g}"] = _sweep_row(score(models[chosen], frames, tolerance))
    return {
        "dataset": str(dataset), "splits": splits,
        "train_seconds": {name: _train_seconds(job.out) for name, job in runs.items()},
        "world_weight": {"val_albedo_l1": {n: splits["val"]["rows"][n]["all"]["albedo_l1"] for n in hybrid_names},
                         "test_albedo_l1": {n: test[n]["all"]["albedo_l1"] for n in hybrid_names},
                         "chosen_on_val": chosen},
        "gain_of_hybrid_over_ssnrb_test": _gain(test[run_name("ssnrb", size)], test[chosen]),
        "gain_of_hybrid_oracle_over_oracle_test": _gain(test["oracle"], test["hybrid_oracle"]),
        "gain_of_hybrid_over_uv_test": _gain(test[run_name("uv", size)], test[chosen]),
        "tolerance_sweep_test": sweep,
    }


def _sweep_row(scored: dict) -> dict:
    return {stratum: {k: scored[stratum].get(k) for k in ("albedo_l1", "fallback_fraction")} for stratum in STRATA}


# -- crop training ---------------------------------------------------------------------------

def step_timing(dataset: Path, size: str, crop: int, batch_size: int, repeats: int = 15) -> dict:
    """Median ms of one training step (forward, loss, backward, AdamW) on full frames and on crops,
    interleaved in one process so that both see the same machine load."""
    import torch

    from ..ml.data.crops import crop_batch
    from ..ml.eval.timing import alternating_median_ms
    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.models.losses import generator_loss
    from ..ml.models.generator import GeneratorConfig, RBufferGenerator

    frames = RefractionFrames(dataset, "train")
    model = RBufferGenerator(GeneratorConfig.for_size("ssnrb", size, num_objects=frames.num_objects,
                                                      bounds=frames.manifest["bounds"]))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    full = frames.batch(range(batch_size))
    batches = {"full": full, "crop": crop_batch(full, crop, seed=0, step=0)}

    def one_step(batch):
        loss, _ = generator_loss("ssnrb", model(batch["opaque"], batch["glass"]), batch, frames.bounds, 0.01)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    # one warm-up step each, then full and crop steps in turn (ml/eval/timing)
    spent = alternating_median_ms([lambda batch=batch: one_step(batch) for batch in batches.values()], repeats,
                                  warmup=1)
    medians = {name: round(ms, 2) for name, ms in zip(batches, spent)}
    return {"ms_per_step_median": medians, "speedup": round(medians["full"] / medians["crop"], 3),
            "repeats": repeats, "batch_size": batch_size}


def crop_study(work: Workspace, dataset: Path, steps: int, size: str, crop: int, seed: int, batch_size: int,
               lr: float) -> dict:
    """ssnrb on full frames vs crops: the same steps, then crops for the full run's wall time."""
    from ..ml.models.checkpoint import load_generator
    from ..ml.data.refraction_frames import RefractionFrames

    runs = work.run_dir("crop_study")
    common = dict(seed=seed, batch_size=batch_size, lr=lr)
    full = TrainJob(dataset, runs / run_name("ssnrb", size, steps=steps), "ssnrb", size, steps,
                    extra=("--crop", 0), **common)  # 0: full frames (train's default crops from 64 px up)
    cropped = TrainJob(dataset, runs / run_name("ssnrb", size, crop=crop, steps=steps), "ssnrb", size, steps,
                       extra=("--crop", crop), **common)
    # one at a time: the two timings must not share the cores with each other
    work.train([full])
    work.train([cropped])
    full_seconds, crop_seconds = _train_seconds(full.out), _train_seconds(cropped.out)
    equal_time_steps = max(1, round(steps * full_seconds / crop_seconds))
    equal_time = TrainJob(dataset, runs / run_name("ssnrb", size, crop=crop, steps=equal_time_steps), "ssnrb",
                          size, equal_time_steps, extra=("--crop", crop), **common)
    work.train([equal_time])
    rows = {}
    for label, job in (("full", full), ("crop_same_steps", cropped), ("crop_same_time", equal_time)):
        model = load_generator(job.out)
        seconds = _train_seconds(job.out)
        rows[label] = {"run": str(job.out), "steps": job.steps, "crop": None if label == "full" else crop,
                       "train_seconds": seconds, "seconds_per_step": round(seconds / job.steps, 4),
                       **{split: score(model, RefractionFrames(dataset, split))["all"] for split in SCORE_SPLITS}}
    full_row, same_time = rows["full"], rows["crop_same_time"]
    return {"dataset": str(dataset), "size": size, "rows": rows,
            "step_timing_interleaved": step_timing(dataset, size, crop, batch_size),
            "speedup_per_step": round(full_row["seconds_per_step"] / rows["crop_same_steps"]["seconds_per_step"], 3),
            "val_r_l1_change_same_steps": round(rows["crop_same_steps"]["val"]["r_l1"] / full_row["val"]["r_l1"] - 1, 4),
            "val_r_l1_change_same_time": round(same_time["val"]["r_l1"] / full_row["val"]["r_l1"] - 1, 4)}


# -- the experiment --------------------------------------------------------------------------

def _environment(threads: int) -> dict:
    import torch

    return {"machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(), "torch": torch.__version__, "threads_per_run": threads,
            "note": "2 shared CPU cores; other agents ran at the same time, so seconds are inflated"}


def run(work_root: str, out: str, steps: int, size: str = "s", resolution: int = 32, frames: int = 64,
        cases=CASES, bunny: str | None = None, seed: int = 0, batch_size: int = 4, lr: float = 2e-3,
        workers: int = 2, crop: int | None = None, crop_data: str | None = None, crop_steps: int = 500,
        bunny_steps: int | None = None) -> dict:
    import torch

    torch.set_num_threads(1)
    work = Workspace(work_root, workers=workers)
    out = Path(out)
    result = {"settings": {"steps": steps, "size": size, "resolution": resolution, "frames": frames, "seed": seed,
                           "bunny_steps": bunny_steps or steps, "batch_size": batch_size, "lr": lr,
                           "world_weights": list(HYBRID_WORLD_WEIGHTS)},
              "environment": _environment(1), "cases": {}}
    datasets = {case: case_dataset(work, case, resolution, frames) for case in cases}
    if bunny:
        datasets["bunny_draft"] = Path(bunny)
    for case, dataset in datasets.items():
        case_steps = (bunny_steps or steps) if case == "bunny_draft" else steps
        jobs = fallback_jobs(dataset, work.run_dir("fallback", f"{case}_{case_steps}steps"), size, case_steps, seed,
                             batch_size, lr)
        started = time.monotonic()
        work.train(list(jobs.values()))
        print(f"{case}: trained in {time.monotonic() - started:.0f} s; scoring")
        result["cases"][case] = {"steps": case_steps, **score_case(dataset, jobs, size)}
    if result["cases"]:
        from ..formats.contract import atomic_write_json

        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "fallback.json", result)
        print_table(result, size)
    if crop is not None:
        if not crop_data:
            raise SystemExit("--crop-study needs --crop-data DATASET (the bunny draft dataset)")
        from ..formats.contract import atomic_write_json

        study = {"settings": {"steps": crop_steps, "size": size, "crop": crop, "seed": seed,
                              "batch_size": batch_size, "lr": lr},
                 "environment": _environment(1), **crop_study(work, Path(crop_data), crop_steps, size, crop, seed,
                                                              batch_size, lr)}
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "crop_training.json", study)
        print(json.dumps({k: study[k] for k in ("speedup_per_step", "val_r_l1_change_same_steps",
                                                 "val_r_l1_change_same_time")}))
    return result


def print_table(result: dict, size: str) -> None:
    for case, scored in result["cases"].items():
        rows = scored["splits"]["test"]["rows"]
        print(f"\n{case} (test frames {scored['splits']['test']['frames']}; albedo L1 / fallback fraction)")
        print(f"{'':24}" + "".join(f"{s:>22}" for s in STRATA))
        print(f"{'pixels':24}" + "".join(f"{rows['oracle'][s]['pixels']:>22}" for s in STRATA))
        for name, row in rows.items():
            cells = []
            for stratum in STRATA:
                l1, fallback = row[stratum].get("albedo_l1"), row[stratum].get("fallback_fraction")
                cell = "-" if l1 is None else f"{l1:.4f}"
                cells.append(cell + (f" / {fallback:.2f}" if fallback is not None else ""))
            print(f"{name:24}" + "".join(f"{c:>22}" for c in cells))
        print("gain of hybrid over ssnrb:", scored["gain_of_hybrid_over_ssnrb_test"],
              "world weight chosen on val:", scored["world_weight"]["chosen_on_val"])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", default="bench/work", help="workspace root (scenes, datasets, runs)")
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--size", default="s")
    parser.add_argument("--res", type=int, default=32, help="resolution of the case datasets")
    parser.add_argument("--frames", type=int, default=64, help="frames of the case datasets")
    parser.add_argument("--cases", nargs="*", default=list(CASES), help=f"case scenes ({', '.join(CASES)}); none: skip")
    parser.add_argument("--bunny", help="also run on this dataset (the bunny draft dataset)")
    parser.add_argument("--bunny-steps", type=int, help="step budget of the --bunny runs (default: --steps)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--crop-study", type=int, metavar="N", help="also measure crop-N training on --crop-data")
    parser.add_argument("--crop-data", help="dataset of the crop study (the bunny draft dataset)")
    parser.add_argument("--crop-steps", type=int, default=500)
    args = parser.parse_args(argv)
    run(args.work, args.out, args.steps, args.size, args.res, args.frames, tuple(args.cases), args.bunny,
        workers=args.workers, crop=args.crop_study, crop_data=args.crop_data, crop_steps=args.crop_steps,
        bunny_steps=args.bunny_steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
