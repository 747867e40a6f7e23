"""B as a residual on the analytic prior against B on the opaque base: the R-buffer table and the flicker table.

    python -m ssnrb bench base [--steps 500] [--seeds 3] [--scenes bunny ...] [--rows ssnrb-analytic ...]

For the built-in bunny, buddha and hemisphere scenes at the draft preset, every B method
is trained with seeds 0..n-1 on each scene (size s, batch 4, lr 2e-3, equal step budgets) on its usual
base and, where the method takes one, on the analytic prior (``--base analytic``); runs
share bench/work with ``bench pareto`` (each run's name says its base). Scored
on each dataset's test split: R.L1 (the method's own reference), L1 against the ray-traced
refracted albedo (all supervised pixels, and apart the pixels where the prior fails, where
the network must do the whole job), mean and std over the seeds, next to the oracle,
identity and analytic references. Flicker: the bunny runs along the stability suite's
24-frame camera arc (bench/stability.py). Writes bench/results/analytic_base.{json,md}.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

from ..errors import SsnrbError
from .stats import cell, mean_std

SCENES = ("bunny", "buddha", "hemisphere")
SIZE = "s"
BATCH_SIZE, LEARNING_RATE = 4, 2e-3
DEFAULT_STEPS = 500
# (row name, method, --base; None: uv, which takes none)
ROWS = (("ssnrb-opaque", "ssnrb", "opaque"), ("ssnrb-analytic", "ssnrb", "analytic"),
        ("screen", "screen", "none"), ("screen-analytic", "screen", "analytic"),
        ("uv", "uv", None), ("hybrid-opaque", "hybrid", "opaque"), ("hybrid-analytic", "hybrid", "analytic"))
REFERENCES = ("oracle", "identity", "analytic")


def _run_name(row: str, method: str, base: str | None, seed: int) -> str:
    # the base is in the name: bench pareto and stability train with the default base (analytic for
    # ssnrb, screen and hybrid since bench/results/analytic_base.md) under the plain name, so a plain
    # name here would pick up a run on another base from the shared bench/work
    return f"{method}_{SIZE}_seed{seed}" if base is None else f"{method}_{base}_{SIZE}_seed{seed}"


def _failed_prior_l1(run_dirs: list, dataset) -> list:
    """Per run: L1 against the ray-traced albedo on supervised pixels where the analytic prior fails."""
    import torch

    from ..ml.data.refraction_frames import RefractionFrames, supervised_mask
    from ..ml.eval.rbuffer_metrics import MaskedMean, mean_abs
    from ..ml.models.checkpoint import load_generator
    from ..ml.models.inference import generator_output, model_bounds, rbuffer_from_output
    from ..ml.refraction.prior import FramesWithPrior, PRIOR_LAYOUT

    start, offsets = 0, {}
    for name, count in PRIOR_LAYOUT:
        offsets[name] = start
        start += count
    valid_channel = offsets["valid"]
    frames = FramesWithPrior(RefractionFrames(dataset, "test", cache=False))
    textures = frames.object_textures() if any("uv" in str(r) or "hybrid" in str(r) for r in run_dirs) else None
    models = [load_generator(run).eval() for run in run_dirs]
    values, shares = [MaskedMean() for _ in models], []
    with torch.inference_mode():
        for start in range(0, len(frames), 8):
            batch = frames.batch(range(start, min(start + 8, len(frames))))
            failed = supervised_mask(batch) & (batch["prior"][:, valid_channel:valid_channel + 1] < 0.5)
            shares.append((int(failed.sum()), int(supervised_mask(batch).sum())))
            for model, value in zip(models, values):
                output = generator_output(model, batch).float()
                result = rbuffer_from_output(model.config.method, output, batch, model_bounds(model), textures)
                value.add(mean_abs(result["rbuffer_texture"], batch["target_albedo"]), failed)
    failed_pixels, supervised = sum(s[0] for s in shares), sum(s[1] for s in shares)
    return [v.value() for v in values], (failed_pixels / supervised if supervised else None)


def run_bench(work_root=None, out="bench/results", steps: int = DEFAULT_STEPS, seeds: int = 3, workers: int = 2,
              progress=print, scenes=SCENES, rows=None) -> dict:
    """Every row of ROWS (or the named ``rows``) on ``scenes``; a subset writes its own result files,
    analytic_base_<scenes>_<rows>.{json,md}, so the full table is never overwritten by a part."""
    unknown = sorted(set(rows or ()) - {row for row, _, _ in ROWS}) + sorted(set(scenes) - set(SCENES))
    if unknown:
        raise SsnrbError(f"bench base knows no row or scene {', '.join(unknown)}; rows: "
                         f"{', '.join(row for row, _, _ in ROWS)}; scenes: {', '.join(SCENES)}")
    selected = [r for r in ROWS if rows is None or r[0] in rows]
    subset = tuple(scenes) != SCENES or len(selected) != len(ROWS)
    stem = ("analytic_base_" + "_".join((*scenes, *(r[0] for r in selected)))) if subset else "analytic_base"
    import torch

    from ..formats import contract
    from ..ml.eval.score import score
    from . import stability
    from ..ssnrb_addon.scenes import failure_cases as cases
    from .workspace import DEFAULT_WORK, TrainJob, Workspace

    torch.set_num_threads(1)
    started = time.monotonic()
    work = Workspace(work_root or DEFAULT_WORK, workers=workers, progress=progress)
    datasets = {scene: work.dataset(work.scene(scene), f"{scene}_draft", "draft") for scene in scenes}
    path_data = work.dataset(work.scene(name="bunny_path", builder=cases.bunny_path_scene), "bunny_path", "draft",
                             frames=cases.PATH_FRAMES, no_beauty=True) if "bunny" in scenes else None
    jobs, runs = [], {}
    for scene in scenes:
        for row, method, base in selected:
            for seed in range(seeds):
                out_dir = work.run_dir(f"{scene}_draft", _run_name(row, method, base, seed))
                runs.setdefault(scene, {}).setdefault(row, []).append(out_dir)
                jobs.append(TrainJob(datasets[scene], out_dir, method, SIZE, steps=steps, seed=seed,
                                     batch_size=BATCH_SIZE, lr=LEARNING_RATE,
                                     extra=("--base", base) if base else ()))
    t = time.monotonic()
    work.train(jobs)
    train_seconds = round(time.monotonic() - t, 1)

    tables = {}
    for scene in scenes:
        progress(f"score {scene}")
        flat = [run for row in runs[scene].values() for run in row]
        scored = score(datasets[scene], flat, REFERENCES, split="test", timing_repeats=5)
        by_run = {r["name"]: r for r in scored["rows"] if r["kind"] == "run"}  # a run is named by its folder
        failed_values, failed_share = _failed_prior_l1(flat, datasets[scene])
        failed_by_run = dict(zip(map(str, flat), failed_values))
        table = {}
        for row, row_runs in runs[scene].items():
            entries = [by_run[run.name] for run in row_runs]
            table[row] = {"r_l1": mean_std([e["r_l1"] for e in entries]),
                          "albedo_l1": mean_std([e["albedo_l1"] for e in entries]),
                          "albedo_l1_where_prior_fails": mean_std([failed_by_run[str(r)] for r in row_runs]),
                          "ms_per_frame": mean_std([e["ms_per_frame"] for e in entries]),
                          "seeds": len(entries)}
        for reference in (r for r in scored["rows"] if r["kind"] == "reference"):
            table[reference["name"]] = {"r_l1": mean_std([reference["r_l1"]]),
                                        "albedo_l1": mean_std([reference["albedo_l1"]]),
                                        "reasons": reference["reasons"], "ms_per_frame": reference["ms_per_frame"]}
        tables[scene] = {"rows": table, "prior_failed_share": failed_share, "glass_pixels": scored["glass_pixels"],
                         "frames": scored["frames"]}

    flicker = {}
    if "bunny" in scenes:  # the camera arc is the bunny's
        progress("flicker along the camera arc")
        frames = stability.load_frames(path_data, ("train", "val", "test"), bounds_from=datasets["bunny"])
        for row, row_runs in runs["bunny"].items():
            values = [stability.flicker_of(stability._load(run), frames)["flicker"] for run in row_runs]
            flicker[row] = mean_std(values)
        for reference in REFERENCES:
            flicker[reference] = mean_std([stability.flicker_of(reference, frames)["flicker"]])

    result = {"what": __doc__.split("\n\n")[1], "steps": steps, "seeds": seeds, "size": SIZE,
              "scenes": list(scenes), "rows": [r[0] for r in selected],
              "batch_size": BATCH_SIZE, "lr": LEARNING_RATE, "tables": tables, "flicker": flicker,
              "train_seconds": train_seconds, "total_seconds": round(time.monotonic() - started, 1),
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads_per_run": 1,
                          "workers": workers, "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None}}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out / f"{stem}.json", result)
    contract.atomic_write_text(out / f"{stem}.md", format_markdown(result))
    return result


def format_markdown(result: dict) -> str:
    lines = ["# B on the analytic prior against B on the opaque base", "",
             f"Written by `python -m ssnrb bench base` (bench/analytic_base.py). {result['seeds']} seeds, "
             f"{result['steps']} steps each, size {result['size']}, batch {result['batch_size']}, lr {result['lr']}; "
             f"test split of each draft dataset (64x64); mean ± std over seeds. Train {result['train_seconds']:.0f} s "
             f"on {result['machine']['cpus']} cores ({result['machine']['workers']} one-thread workers).", ""]
    part = (result.get("rows") and len(result["rows"]) != len(ROWS)) or tuple(result.get("scenes", SCENES)) != SCENES
    if part:
        lines += [f"A part of the table: `--scenes {' '.join(result['scenes'])} "
                  f"--rows {' '.join(result['rows'])}`.", ""]
    for scene, table in result["tables"].items():
        share = table["prior_failed_share"]
        lines += [f"## {scene} ({table['frames']} test frames, {table['glass_pixels']} glass pixels; the prior fails "
                  f"on {share:.1%} of the supervised ones)" if share is not None else f"## {scene}", "",
                  "| method | R.L1 | albedo L1 | albedo L1 where the prior fails | ms/frame |", "|---|---|---|---|---|"]
        for name, row in table["rows"].items():
            lines.append(f"| {name} | {cell(row['r_l1'])} | {cell(row['albedo_l1'])} | "
                         f"{cell(row.get('albedo_l1_where_prior_fails'))} | "
                         f"{row['ms_per_frame']['mean'] if isinstance(row['ms_per_frame'], dict) else row['ms_per_frame']:.1f} |")
        lines.append("")
    lines += ["## Flicker along the bunny camera arc (mean |Δpred − Δtruth| per pixel, truth = ray-traced albedo)", "",
              "| method | flicker |", "|---|---|"]
    lines += [f"| {name} | {cell(value)} |" for name, value in result["flicker"].items()]
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(args.work, args.out, steps=args.steps or DEFAULT_STEPS, seeds=getattr(args, "seeds", None) or 3,
                       scenes=tuple(args.scenes or SCENES), rows=args.rows)
    print(format_markdown(result))
    return 0
