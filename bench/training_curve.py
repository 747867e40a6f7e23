"""Val error against training minutes: what each minute of a Bake's training buys.

    python -m ssnrb bench training-curve [--scenes bunny ...] [--seeds 3] [--steps 2000] [--work bench/work]
        [--out bench/results]   -> bench/results/training_curve.{json,md,png}

Trains what a Bake trains on each template's draft dataset (bench gate's: B size s on the analytic base, 2000 steps,
cosine schedule, the gate on) but with ``--full-budget`` (no stall stop), into WORK/runs/training_curve/SCENE_seedN
(a finished run is reused), and reads each run's val albedo L1, logged every 200 steps (log.jsonl), at the
wall-clock minute of that step, on this machine's 2 cores; beside them the gate's other candidates on the same val
frames (the prior alone, refraction ignored; shipped.json) as flat lines. Each point is a minute into one
2000-step run, not a run of that many minutes (the learning rate has not decayed at the earlier points), so the
curve bounds from above what a shorter budget reaches. Mean ± std over the seeds.
"""

from __future__ import annotations

import re
from pathlib import Path

from .stats import cell, mean_std, write_results

RUN_NAME = re.compile(r"^(?P<scene>.+)_seed(?P<seed>\d+)$")
WITHIN = 0.01  # "done": the first point within 1 % of the run's final val error


def _run_curve(run: Path) -> dict | None:
    """{step: (minutes, val albedo L1)} of one run, and its candidates' val scores; None without a finished log."""
    from ..formats.run_folder import LOG_NAME, read_log, shipped_record

    shipped = shipped_record(run)
    if shipped is None or not (run / LOG_NAME).is_file():
        return None
    seconds, val = {}, {}
    for entry in read_log(run):
        if entry.get("split") == "train" and "seconds" in entry:
            seconds[entry["step"]] = entry["seconds"]
        elif entry.get("split") == "val" and entry.get("albedo_l1") is not None:
            val[entry["step"]] = entry["albedo_l1"]
    if not val or not seconds:
        return None
    logged = sorted(seconds)

    def minutes_at(step):  # the last train entry at or before the val step (train entries come every few steps)
        before = [s for s in logged if s <= step] or logged[:1]
        return seconds[before[-1]] / 60.0

    candidates = {c["name"]: c["albedo_l1"] for c in shipped["candidates"]}
    return {"points": {step: (minutes_at(step), val[step]) for step in sorted(val)}, "candidates": candidates,
            "shipped": shipped["shipped"]}


def collect(runs_folder) -> dict:
    """-> {scene: {steps, minutes, trained, prior, straight, seeds, minutes_to_final}} from the runs in the folder."""
    runs: dict[str, list] = {}
    for run in sorted(Path(runs_folder).iterdir()):
        match = RUN_NAME.match(run.name)
        if run.is_dir() and match and (curve := _run_curve(run)):
            runs.setdefault(match["scene"], []).append(curve)
    scenes = {}
    for scene, curves in runs.items():
        steps = sorted(set.intersection(*(set(c["points"]) for c in curves)))
        minutes = [mean_std([c["points"][s][0] for c in curves]) for s in steps]
        trained = [mean_std([c["points"][s][1] for c in curves]) for s in steps]
        final = trained[-1]["mean"]
        done = next(i for i, t in enumerate(trained) if t["mean"] <= final * (1 + WITHIN))
        scenes[scene] = {
            "seeds": len(curves), "steps": steps, "minutes": minutes, "trained": trained,
            "prior": mean_std([c["candidates"].get("prior") for c in curves]),
            "straight": mean_std([c["candidates"].get("straight") for c in curves]),
            "shipped": [c["shipped"] for c in curves],
            "minutes_to_final": minutes[done]["mean"], "step_to_final": steps[done]}
    return scenes


def format_markdown(result: dict) -> str:
    lines = ["# Val albedo L1 against training minutes (the Bake's training, full budget)", "",
             "B size s on the analytic base, the Bake's 2000 steps with a cosine schedule, 2 cores; val albedo L1 "
             "every 200 steps at the minute of that step (mean ± std over seeds). A point is a minute into a "
             "2000-step run, not a run that long. `done`: the first point within 1 % of the final.", "",
             "| scene | seeds | prior | refraction ignored | trained at 200 steps | final (2000) | done at | "
             "minutes in all |", "|---|---|---|---|---|---|---|---|"]
    for scene, entry in result["scenes"].items():
        lines.append(f"| {scene} | {entry['seeds']} | {cell(entry['prior'])} | {cell(entry['straight'])} | "
                     f"{cell(entry['trained'][0])} | {cell(entry['trained'][-1])} | step {entry['step_to_final']}, "
                     f"{entry['minutes_to_final']:.1f} min | {entry['minutes'][-1]['mean']:.1f} |")
    lines += ["", "Per step (minutes; val albedo L1):", "",
              "| scene | " + " | ".join(str(s) for s in next(iter(result["scenes"].values()))["steps"]) + " |",
              "|---|" + "---|" * len(next(iter(result["scenes"].values()))["steps"])]
    for scene, entry in result["scenes"].items():
        lines.append(f"| {scene} | " + " | ".join(f"{m['mean']:.1f}: {t['mean']:.4f}"
                                                  for m, t in zip(entry["minutes"], entry["trained"])) + " |")
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = result["scenes"]
    figure, axes = plt.subplots(1, len(scenes), figsize=(4 * len(scenes), 3.2), squeeze=False)
    for axis, (scene, entry) in zip(axes[0], scenes.items()):
        minutes = [m["mean"] for m in entry["minutes"]]
        mean = [t["mean"] for t in entry["trained"]]
        std = [t["std"] for t in entry["trained"]]
        axis.errorbar(minutes, mean, yerr=std, marker="o", markersize=3, label="trained B")
        for name, style in (("prior", "--"), ("straight", ":")):
            if entry[name]["mean"] is not None:
                axis.axhline(entry[name]["mean"], linestyle=style, color="grey",
                             label="prior" if name == "prior" else "refraction ignored")
        axis.set_title(scene)
        axis.set_xlabel("minutes of training")
        axis.set_ylabel("val albedo L1")
    axes[0][0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run(args) -> int:
    from ..vocabulary import SCENE_TEMPLATES
    from .gate import BAKE_SIZE, BAKE_STEPS, bake_dataset
    from .workspace import DEFAULT_WORK, TrainJob, Workspace

    work = Workspace(getattr(args, "work", None) or DEFAULT_WORK)
    steps = getattr(args, "steps", None) or BAKE_STEPS
    for scene in getattr(args, "scenes", None) or list(SCENE_TEMPLATES):
        dataset = bake_dataset(work, scene)  # bench gate's
        work.train([TrainJob(dataset, work.run_dir("training_curve", f"{scene}_seed{seed}"), "ssnrb", BAKE_SIZE,
                             steps, seed=seed, gate=True, extra=("--full-budget",))
                    for seed in range(getattr(args, "seeds", None) or 3)])
    result = {"scenes": collect(work.run_dir("training_curve")), "steps": steps}
    markdown = format_markdown(result)
    write_results(args.out, "training_curve", result, markdown)
    plot(result, Path(args.out) / "training_curve.png")
    print(markdown)
    return 0
