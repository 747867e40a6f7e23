"""Table 1 on the paper's three scenes: every method, 3 training seeds, scored against 1024-spp references.

    python -m ssnrb bench table1 [--scenes bunny buddha hemisphere] [--seeds 3] [--steps 500] [--res 64]
        -> bench/results/table1.{json,md} (table1_RES.{json,md} for another --res)

Per scene (draft preset, 64 px; or the draft's frames at --res pixels): the dataset's test
frames get their reference beauty (``export --reference-spp``, the preset's 1024 spp) and
``evaluate`` (ml/eval/evaluate.py) scores every row against it. Per seed: the B runs of
``bench base`` (same names, so they are reused: ssnrb, screen and hybrid on the analytic base,
CrystalNet-UV's uv head; size s, 500 steps), an R (factored head with the direct-light input,
train-renderer's defaults; size s, 500 steps, the same seed) trained on each B's predicted
R-buffers, and GlassNet's own R (the same inputs but the R-buffer); evaluate adds the oracle,
identity and analytic R-buffers through the SSNRB R. Each number is the mean over the seeds
with its std; a difference from the column's best learned method smaller than 2 std (the
larger of the two) is marked a tie. Stage ms are evaluate's (batch 1, 1 torch thread, median
of warm runs), averaged over seeds.
"""

from __future__ import annotations

import time

from ..errors import SsnrbError
from ..vocabulary import PRESETS
from .stats import cell, machine_facts, mean_std, write_results

SCENES = ("bunny", "buddha", "hemisphere")
PRESET = "draft"
SIZE, BATCH_SIZE, LEARNING_RATE, DEFAULT_STEPS = "s", 4, 2e-3, 500
# Table row -> (B method, --base), named as bench base names them (_b_run_name); glassnet has no B
GENERATORS = {"uv": ("uv", None), "screen": ("screen", "analytic"), "ssnrb": ("ssnrb", "analytic"),
              "hybrid": ("hybrid", "analytic")}
LEARNED = ("glassnet", "uv", "screen", "ssnrb", "hybrid")
ORDER = LEARNED + ("analytic", "identity", "oracle")
LABELS = {"glassnet": "GlassNet", "uv": "CrystalNet-UV", "screen": "Screen (NDC)", "ssnrb": "SSNRB",
          "hybrid": "SSNRB + UV fallback", "analytic": "analytic prior (no weights)",
          "identity": "identity R-buffer", "oracle": "oracle R-buffer"}


def _b_run_name(method: str, base: str | None, seed: int) -> str:
    """bench base's name for the same B (analytic_base._run_name), so its runs are reused."""
    return f"{method}_{SIZE}_seed{seed}" if base is None else f"{method}_{base}_{SIZE}_seed{seed}"


def _needs_references(dataset) -> bool:
    from ..formats import contract

    manifest = contract.read_manifest(dataset)
    return any(not (contract.frame_dir(dataset, i) / contract.REFERENCE_FILE).is_file()
               for i in contract.frames_of_split(manifest, contract.REFERENCE_SPLIT))


def _suffix(resolution: int) -> str:
    """What names a table at another resolution than the preset's: its datasets, runs and result files."""
    return "" if resolution == PRESETS[PRESET]["resolution"] else f"_{resolution}"


def dataset_name(scene: str, resolution: int) -> str:
    """The draft dataset of ``bench base`` / ``pareto`` at the preset's size, a sibling at any other."""
    return f"{scene}_draft{_suffix(resolution)}"


def run_bench(work_root=None, out="bench/results", steps: int = DEFAULT_STEPS, seeds: int = 3, workers: int = 2,
              scenes=SCENES, resolution: int | None = None, progress=print) -> dict:
    import torch

    from ..ml.eval.evaluate import evaluate
    from .workspace import DEFAULT_WORK, RendererJob, TrainJob, Workspace, run_logged, ssnrb_command

    unknown = sorted(set(scenes) - set(SCENES))
    if unknown:
        raise SsnrbError(f"bench table1 knows no scene {', '.join(unknown)}; scenes: {', '.join(SCENES)}")
    resolution = resolution or PRESETS[PRESET]["resolution"]
    suffix = _suffix(resolution)
    res = resolution if suffix else None  # export's --res, only where it differs from the preset's
    torch.set_num_threads(1)
    started = time.monotonic()
    work = Workspace(work_root or DEFAULT_WORK, workers=workers, progress=progress)
    datasets = {}
    for scene in scenes:
        blend = work.scene(scene)
        data = datasets[scene] = work.dataset(blend, dataset_name(scene, resolution), PRESET, res=res)
        if _needs_references(data):  # a dataset exported before --reference-spp: a re-run adds only those
            progress(f"reference beauty of {scene}'s test frames")
            run_logged(ssnrb_command("export", blend, "--out", data, "--preset", PRESET,
                                     *(("--res", res) if res else ())),
                       data.parent / f"{data.name}.references.log", threads=2)
    b_jobs, r_jobs, runs = [], [], {}
    for scene in scenes:
        for seed in range(seeds):
            folder, renderers = dataset_name(scene, resolution), []
            for row, (method, base) in GENERATORS.items():
                generator = TrainJob(datasets[scene], work.run_dir(folder, _b_run_name(method, base, seed)), method,
                                     SIZE, steps=steps, seed=seed, batch_size=BATCH_SIZE, lr=LEARNING_RATE,
                                     extra=("--base", base) if base else ())
                b_jobs.append(generator)
                renderers.append(RendererJob(datasets[scene], work.run_dir(folder, f"table1_r_{row}_seed{seed}"),
                                             steps=steps, generator=generator.out, size=SIZE, seed=seed,
                                             batch_size=BATCH_SIZE, lr=LEARNING_RATE, extra=("--head", "factored")))
            renderers.append(RendererJob(datasets[scene], work.run_dir(folder, f"table1_r_glassnet_seed{seed}"),
                                         steps=steps, size=SIZE, seed=seed, batch_size=BATCH_SIZE, lr=LEARNING_RATE,
                                         extra=("--head", "factored")))
            r_jobs += renderers
            runs[scene, seed] = [job.out for job in renderers]
    t = time.monotonic()
    work.train(b_jobs)
    work.train(r_jobs)
    train_seconds = round(time.monotonic() - t, 1)

    reports = {}
    for (scene, seed), renderer_runs in runs.items():
        progress(f"evaluate {scene} seed {seed}")
        report = evaluate([str(run) for run in renderer_runs], datasets[scene],
                          work.root / "table1" / f"{scene}{suffix}" / f"seed{seed}", timing_repeats=5, progress=False)
        reports.setdefault(scene, []).append(report)
    result = {"machine": machine_facts(), "steps": steps, "seeds": seeds, "size": SIZE, "resolution": resolution,
              "train_seconds": train_seconds, "seconds": round(time.monotonic() - started, 1),
              "scenes": {scene: _aggregate(scene_reports) for scene, scene_reports in reports.items()}}
    write_results(out, f"table1{suffix}", result, format_markdown(result))
    return result


def _aggregate(reports: list) -> dict:
    """Per method: each metric's and stage time's mean ± std over the seeds' reports, and the target note."""
    from ..ml.eval.report import TABLE_COLUMNS, TIME_COLUMNS

    rows = {}
    for method in ORDER:
        found = [next((r for r in report["rows"] if r["method"] == method), None) for report in reports]
        found = [r for r in found if r is not None]
        if not found:
            continue
        rows[method] = {
            "metrics": {name: mean_std([r["metrics"].get(name) for r in found]) for name, _, _ in TABLE_COLUMNS},
            "timing_ms": {name: mean_std([r["timing_ms"].get(name) for r in found]) for name, _ in TIME_COLUMNS},
        }
    return {"frames": reports[0]["frames"], "frames_with_glass": reports[0]["frames_with_glass"],
            "image_target": reports[0]["image_target"], "rows": rows}


def ties_and_best(rows: dict, name: str, better: str) -> tuple[str | None, set]:
    """The best learned method of a column, and the learned methods within 2 std of it (ties)."""
    scored = {m: rows[m]["metrics"][name] for m in LEARNED
              if m in rows and rows[m]["metrics"][name]["mean"] is not None}
    if not scored:
        return None, set()
    pick = min if better == "lower" else max
    best = pick(scored, key=lambda m: scored[m]["mean"])
    ties = {m for m, s in scored.items() if m != best
            and abs(s["mean"] - scored[best]["mean"]) < 2 * max(s["std"] or 0.0, scored[best]["std"] or 0.0)}
    return best, ties


def ssnrb_ahead(rows: dict, name: str, better: str, other: str) -> str:
    """'ahead', 'tie' or 'behind': SSNRB against ``other`` on one column, beyond 2 std."""
    if "ssnrb" not in rows or other not in rows:
        return "n/a"
    a, b = rows["ssnrb"]["metrics"][name], rows[other]["metrics"][name]
    if a["mean"] is None or b["mean"] is None:
        return "n/a"
    gap = (b["mean"] - a["mean"]) if better == "lower" else (a["mean"] - b["mean"])
    if abs(gap) < 2 * max(a["std"] or 0.0, b["std"] or 0.0):
        return "tie"
    return "ahead" if gap > 0 else "behind"


def format_markdown(result: dict) -> str:
    from ..ml.eval.report import TABLE_COLUMNS, TIME_COLUMNS

    columns = [(n, t, b) for n, t, b in TABLE_COLUMNS if n not in ("lpips", "dists")]
    scenes = ", ".join(result["scenes"])
    lines = [f"# Table 1: {scenes}; mean ± std over {result['seeds']} seeds (size {result['size']}, "
             f"{result['steps']} steps)", "",
             "Bold: the column's best learned method; *(tie)*: within 2 std of it. LPIPS and DISTS are left out "
             "(their weights cannot be downloaded here).", ""]
    for scene, table in result["scenes"].items():
        rows = table["rows"]
        lines += [f"## {scene} (draft, {result.get('resolution', 64)} px; {table['frames']} test frames, "
                  f"{table['frames_with_glass']} with glass; "
                  f"images against {table['image_target']})", ""]
        header = (["Method"] + [f"{t} {'↓' if b == 'lower' else '↑'}" for _, t, b in columns]
                  + [t for _, t in TIME_COLUMNS])
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        marks = {name: ties_and_best(rows, name, better) for name, _, better in columns}
        for method, row in rows.items():
            cells = [LABELS[method]]
            for name, _, _ in columns:
                text = cell(row["metrics"][name])
                best, ties = marks[name]
                if method == best:
                    text = f"**{text}**"
                elif method in ties:
                    text += " *(tie)*"
                cells.append(text)
            cells += [f"{row['timing_ms'][name]['mean']:.1f}" if row["timing_ms"][name]["mean"] is not None else "-"
                      for name, _ in TIME_COLUMNS]
            lines.append("| " + " | ".join(cells) + " |")
        verdicts = []
        for other in ("glassnet", "uv"):
            states = {t: ssnrb_ahead(rows, n, b, other) for n, t, b in columns}
            ahead = [t for t, v in states.items() if v == "ahead"]
            rest = [f"{t} {v}" for t, v in states.items() if v not in ("ahead", "n/a")]
            verdicts.append(f"SSNRB against {LABELS[other]}: ahead beyond 2 std on {', '.join(ahead) or 'nothing'}"
                            + (f"; {', '.join(rest)}" if rest else ""))
        lines += ["", *[f"- {v}." for v in verdicts], ""]
    lines.append(f"Training {result['train_seconds']:.0f} s, whole run {result['seconds']:.0f} s on "
                 f"{result['machine']['cpus']} cores.")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out, steps=args.steps or DEFAULT_STEPS,
                       seeds=args.seeds or 3, scenes=tuple(args.scenes or SCENES),
                       resolution=getattr(args, "res", None))
    print(format_markdown(result))
    return 0
