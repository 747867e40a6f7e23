"""What the Bake ships on each built-in scene and stability case: the gate's candidates on val, all of them on test.

    ./run ssnrb bench gate [--scenes bunny ... offscreen ...] [--seeds 3] [--steps 2000] [--work bench/work]
        [--out bench/results] -> bench/results/gate.{json,md} (scenes not run again keep their rows)

Scenes: the built-in templates and the stability suite's own case scenes (prisms bending rays off-screen,
behind a pillar and into total internal reflection; five stacked panes). Each scene is exported at the draft
preset without test references (as the Bake does) and trained as the Bake trains (``train --size s --steps
2000``, gate on) with seeds 0..n-1. The gate's own numbers (val albedo L1 of the trained B, the prior alone,
refraction ignored) come from each run's shipped.json; the test split is then scored with ``score`` for the
shipped run, the trained B by its own checkpoint, and the identity, analytic and oracle references, and the
gate's prior candidate as the bake would ship it. Target (issue #25): shipped albedo L1 at most min(prior as
shipped, identity); score's analytic reference beside it.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..vocabulary import SCENE_TEMPLATES
from .stats import cell, machine_facts, mean_std, write_results
from .workspace import DEFAULT_WORK, TrainJob, Workspace

BAKE_SIZE, BAKE_STEPS = "s", 2000  # the Bake's defaults (ssnrb_addon/properties.py)
REFERENCES = ("identity", "analytic", "oracle")


def _scored(dataset: Path, run: Path, trained: Path) -> dict:
    from ..formats.run_folder import CANDIDATES_DIR
    from ..ml.eval.score import score

    # one score call per run: score names a run by its folder, and the trained checkpoint lives in the same one
    rows = [score(dataset, runs=[run], methods=[], split="test", timing_repeats=1)["rows"][0],
            score(dataset, runs=[run / CANDIDATES_DIR / "prior"], methods=[], split="test",
                  timing_repeats=1)["rows"][0],
            score(dataset, runs=[trained], methods=list(REFERENCES), split="test", timing_repeats=1)["rows"]]
    rows = [rows[0], rows[1], *rows[2]]
    names = ["shipped", "prior_as_shipped", "trained"] + list(REFERENCES)
    return {name: {"albedo_l1": row["albedo_l1"], "r_l1": row["r_l1"]} for name, row in zip(names, rows)}


STABILITY_SCENES = ("offscreen", "occluded", "tir", "layers5")  # the stability suite's own scenes (bench/stability.py)


def _blend(work: Workspace, scene: str) -> Path:
    """A built-in template, or one of the stability suite's case scenes (ssnrb_addon/scenes/failure_cases.py)."""
    if scene in SCENE_TEMPLATES:
        return work.scene(scene)
    from ..ssnrb_addon.scenes import failure_cases

    if scene not in failure_cases.BUILDERS:
        from ..errors import SsnrbError

        raise SsnrbError(f"bench gate: unknown scene {scene!r}; choose templates ({', '.join(SCENE_TEMPLATES)}) or "
                         f"stability cases ({', '.join(failure_cases.BUILDERS)})")
    return work.scene(name=scene, builder=failure_cases.BUILDERS[scene])


def bake_dataset(work: Workspace, scene: str) -> Path:
    """The Bake's export of ``scene`` (a built-in template or a stability case scene): the draft preset without
    test references, made in ``work`` if missing."""
    return work.dataset(_blend(work, scene), f"{scene}_draft_bake", reference_spp="0")


def bake_jobs(work: Workspace, scene: str, seeds, steps: int = BAKE_STEPS) -> tuple[Path, list[TrainJob]]:
    """The Bake of ``scene``: its export (bake_dataset), and one training job per seed as the Bake trains (gate
    on), in ``work``'s runs/gate/SCENE_seedN."""
    dataset = bake_dataset(work, scene)
    return dataset, [TrainJob(dataset, work.run_dir("gate", f"{scene}_seed{seed}"), "ssnrb", BAKE_SIZE, steps,
                              seed=seed, gate=True) for seed in seeds]


def kept_scenes(earlier: Path, scenes, steps: int, seeds: int) -> dict:
    """The earlier results' scenes that are not run again, where they were trained alike (steps and seeds)."""
    if not earlier.is_file():
        return {}
    previous = json.loads(earlier.read_text())
    if previous.get("steps") != steps or previous.get("seeds") != seeds:
        return {}
    return {name: rows for name, rows in previous["scenes"].items() if name not in scenes}


def run(args) -> int:
    from ..formats.run_folder import list_checkpoints, shipped_record

    scenes = args.scenes or list(SCENE_TEMPLATES) + list(STABILITY_SCENES)
    seeds = range(args.seeds or 3)
    steps = args.steps or BAKE_STEPS
    work = Workspace(args.work or DEFAULT_WORK)
    per_scene = kept_scenes(Path(args.out or "bench/results") / "gate.json", scenes, steps, len(seeds))
    for scene in scenes:
        dataset, jobs = bake_jobs(work, scene, seeds, steps)
        work.train(jobs)
        seeds_out = []
        for job in jobs:
            record = shipped_record(job.out)
            val = {c["name"]: c["albedo_l1"] for c in record["candidates"]}
            test = _scored(dataset, job.out, list_checkpoints(job.out)[-1])
            seeds_out.append({"seed": job.seed, "shipped": record["shipped"], "val_albedo_l1": val,
                              "prior_failure_share": record.get("prior_failure_share"), "test": test})
            print(f"{scene} seed {job.seed}: ships {record['shipped']}; test albedo L1 shipped "
                  f"{test['shipped']['albedo_l1']:.4f}, identity {test['identity']['albedo_l1']:.4f}, prior "
                  f"{test['analytic']['albedo_l1']:.4f}, trained {test['trained']['albedo_l1']:.4f}", flush=True)
        per_scene[scene] = seeds_out
        # after every scene, so a stopped bench keeps what it measured (a re-run reuses the trained runs)
        result = {"steps": steps, "size": BAKE_SIZE, "seeds": len(seeds), "scenes": per_scene,
                  "machine": machine_facts()}
        write_results(args.out or "bench/results", "gate", result, _markdown(result))
    return 0


def _markdown(result: dict) -> str:
    lines = ["# What the Bake ships (`./run ssnrb bench gate`)", "",
             f"Draft preset (64 px, no test references), `train --size {result['size']} --steps {result['steps']}`"
             f" with the gate (and its stall stop at step 400 where B is no better than the prior on val), "
             f"{result['seeds']} seed(s). Albedo L1 on the **test** split (mean ± std over seeds); "
             "shipped: what the run folder stands for; trained: the trained B's own checkpoint; prior as shipped: "
             "the gate's prior candidate (a B of size none: the opaque point where the prior fails); prior "
             "reference: score's analytic row (its stand-in points there, which no bake ships and the preview "
             "does not show); target: shipped ≤ min(prior as shipped, identity).", "",
             "| scene | shipped (count) | shipped | trained | prior as shipped | prior reference | identity | oracle "
             "| prior fails | met |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    order = list(SCENE_TEMPLATES) + list(STABILITY_SCENES)  # the templates, then the stability cases, however re-run
    scenes = sorted(result["scenes"].items(), key=lambda item: order.index(item[0]) if item[0] in order else len(order))
    for scene, seeds in scenes:
        def stat(name):
            return mean_std([s["test"][name]["albedo_l1"] for s in seeds])
        counts = {}
        for s in seeds:
            counts[s["shipped"]] = counts.get(s["shipped"], 0) + 1
        shipped = stat("shipped")
        bound = min(stat("prior_as_shipped")["mean"], stat("identity")["mean"])
        met = "yes" if shipped["mean"] <= bound * (1 + 1e-9) else f"no (+{shipped['mean'] / bound - 1:.1%})"
        fails = mean_std([s["prior_failure_share"] for s in seeds])
        lines.append(f"| {scene} | {', '.join(f'{k} {v}' for k, v in sorted(counts.items()))} | {cell(shipped)} | "
                     f"{cell(stat('trained'))} | {cell(stat('prior_as_shipped'))} | {cell(stat('analytic'))} | "
                     f"{cell(stat('identity'))} | "
                     f"{cell(stat('oracle'))} | {fails['mean']:.1%} | {met} |")
    lines += ["", "The gate's own choice is on val (shipped.json); the test split is the check that it carries over.",
              "", "```json", json.dumps(result["machine"]), "```", ""]
    return "\n".join(lines)
