"""Can a network decide per pixel where the prior's point is worse than another? Bounds and learned gates.

    ./run ssnrb bench takeover [--scenes bunny buddha gem] [--seeds 3] [--steps 2000] [--work bench/work]
        [--out bench/results] -> bench/results/takeover.{json,md}

Issue #25 asks for a design in which B takes over, pixel by pixel, where the analytic prior has no answer or a
wrong one. Before such a head goes into B, this measures what it could gain. Each scene is the Bake's draft
export (bench gate's, no test references). Candidates per glass pixel, scored by albedo L1 on the test split as
``score`` scores it:

- the prior as a bake ships it (the pixel's opaque point where it fails), refraction ignored (identity), and a B
  that predicts the point itself (``--base opaque``, size s, the Bake's steps; the paper's B);
- the per-pixel best of two candidates, chosen with the traced target: a bound no gate reaches;
- a learned gate: a small MLP over what a head of B sees at run time (the prior's validity and reasons, its
  on-screen displacement and how it varies between neighbours, the other candidate's distance on screen, the
  opaque albedo at both candidates' points), trained on the train split to pick the candidate with the lower
  error (logistic loss weighted by the error at stake), scored on test.

A gate that beats the prior on test would be worth a head in B; one that only wins on train is fitting the
frames' colour coincidences.
"""

from __future__ import annotations

import json
from pathlib import Path

from .gate import BAKE_SIZE, BAKE_STEPS, bake_dataset
from .stats import cell, machine_facts, mean_std, write_results
from .workspace import DEFAULT_WORK, TrainJob, Workspace

DEFAULT_SCENES = ("bunny", "buddha", "gem")
GATE_STEPS, GATE_BATCH, GATE_WIDTH, GATE_LR = 3000, 4096, 32, 3e-3
ROWS = ("prior", "identity", "oracle", "direct_b", "best_prior_identity", "best_prior_direct_b",
        "gate_prior_identity", "gate_prior_direct_b")


def _pixels(dataset: Path, split: str, direct_b) -> dict:
    """Per supervised glass pixel of ``split``: each candidate's albedo error and the gate's features."""
    import torch
    import torch.nn.functional as F

    from ..formats.frames import GLASS_AS_STORED, OPAQUE_INPUT_LAYOUT, layout_slice
    from ..formats.refraction_prior import PRIOR_LAYOUT
    from ..ml.data.refraction_frames import RefractionFrames, supervised_mask
    from ..ml.eval.rbuffer_metrics import mean_abs
    from ..ml.eval.score import scored_result
    from ..ml.models.inference import rbuffer_from_output
    from ..ml.refraction.prior import PRIOR_POSITION, FramesWithPrior
    from ..ml.refraction.projection import lookup
    from ..ml.refraction.references import reference_result

    flags = slice(layout_slice(PRIOR_LAYOUT, "valid").start, None)  # the prior's validity and failure reasons
    frames = FramesWithPrior(RefractionFrames(dataset, split, cache=False, glass_as=GLASS_AS_STORED))
    parts: dict[str, list] = {}
    with torch.inference_mode():
        for start in range(0, len(frames), 8):
            batch = frames.batch(range(start, min(start + 8, len(frames))))
            mask = supervised_mask(batch)[:, 0]
            prior = batch["prior"]
            from_prior = rbuffer_from_output("ssnrb", prior[:, PRIOR_POSITION], batch, frames.bounds)
            from_b = scored_result(direct_b, batch, frames.bounds, None)
            width = prior.shape[-1]
            albedo = batch["opaque"][:, layout_slice(OPAQUE_INPUT_LAYOUT, "albedo")]
            at_prior, at_b = lookup(albedo, from_prior["ndc"]), lookup(albedo, from_b["ndc"])
            apart = (from_prior["ndc"] - from_b["ndc"]).norm(dim=1, keepdim=True) * (width / 2)
            shifted = (from_prior["ndc"] - F.avg_pool2d(from_prior["ndc"], 3, 1, 1)).norm(dim=1, keepdim=True)
            features = torch.cat([prior[:, flags], apart.clamp(max=64) / 16, (shifted * width / 2).clamp(max=64) / 4,
                                  at_prior, at_b, albedo], dim=1)
            target = batch["target_albedo"]
            errors = {"prior": mean_abs(from_prior["rbuffer_texture"], target),
                      "identity": mean_abs(reference_result("identity", batch)["rbuffer_texture"], target),
                      "oracle": mean_abs(reference_result("oracle", batch)["rbuffer_texture"], target),
                      "direct_b": mean_abs(from_b["rbuffer_texture"], target)}
            parts.setdefault("features", []).append(features.permute(0, 2, 3, 1)[mask])
            parts.setdefault("prior_valid", []).append(prior[:, flags][:, 0][mask] > 0.5)
            for name, error in errors.items():
                parts.setdefault(name, []).append(error[:, 0][mask])
    return {name: torch.cat(values) for name, values in parts.items()}


def learned_gate(train: dict, test: dict, other: str, seed: int, steps: int = GATE_STEPS):
    """Which pixels of ``train`` and ``test`` a small MLP, fitted on ``train`` for ``steps``, hands to ``other``
    instead of the prior."""
    import torch
    import torch.nn.functional as F

    torch.manual_seed(seed)
    features = train["features"]
    mean, spread = features.mean(0), features.std(0) + 1e-6
    net = torch.nn.Sequential(torch.nn.Linear(features.shape[1], GATE_WIDTH), torch.nn.ReLU(),
                              torch.nn.Linear(GATE_WIDTH, GATE_WIDTH), torch.nn.ReLU(), torch.nn.Linear(GATE_WIDTH, 1))
    optimiser = torch.optim.Adam(net.parameters(), GATE_LR)
    inputs = (features - mean) / spread
    better = (train[other] < train["prior"]).float()
    stake = (train["prior"] - train[other]).abs()
    for _ in range(steps):
        pick = torch.randint(0, len(inputs), (GATE_BATCH,))
        loss = (F.binary_cross_entropy_with_logits(net(inputs[pick])[:, 0], better[pick], reduction="none")
                * stake[pick]).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        return {split: net((pixels["features"] - mean) / spread)[:, 0] > 0 for split, pixels in
                (("train", train), ("test", test))}


def _scores(pixels: dict, handed: dict) -> dict:
    """Albedo L1 of every row on these pixels, all of them and where the prior failed."""
    import torch

    rows = {name: pixels[name] for name in ("prior", "identity", "oracle", "direct_b")}
    rows["best_prior_identity"] = torch.minimum(pixels["prior"], pixels["identity"])
    rows["best_prior_direct_b"] = torch.minimum(pixels["prior"], pixels["direct_b"])
    for other, pick in handed.items():
        rows[f"gate_prior_{other}"] = torch.where(pick, pixels[other], pixels["prior"])
    failed = ~pixels["prior_valid"]
    return {"all": {name: float(values.mean()) for name, values in rows.items()},
            "prior_failed": {name: float(values[failed].mean()) if failed.any() else None
                             for name, values in rows.items()},
            "handed_over": {other: float(pick.float().mean()) for other, pick in handed.items()},
            "prior_failed_share": float(failed.float().mean()), "pixels": int(len(failed))}


def measure_scene(work: Workspace, scene: str, seeds, steps: int) -> dict:
    import torch

    from ..formats import contract
    from ..ml.eval.score import load_scored_run

    dataset = bake_dataset(work, scene)  # bench gate's, shared through the work folder
    jobs = [TrainJob(dataset, work.run_dir("takeover", f"{scene}_direct_seed{seed}"), "ssnrb", BAKE_SIZE, steps,
                     seed=seed, extra=("--base", "opaque")) for seed in seeds]
    work.train(jobs)
    manifest = contract.read_manifest(dataset)
    per_seed = []
    for seed, job in zip(seeds, jobs):
        direct_b = load_scored_run(job.out, manifest, torch.device("cpu"))
        train, test = _pixels(dataset, "train", direct_b), _pixels(dataset, "test", direct_b)
        handed = {other: learned_gate(train, test, other, seed) for other in ("identity", "direct_b")}
        per_seed.append({split: _scores(pixels, {other: picks[split] for other, picks in handed.items()})
                         for split, pixels in (("train", train), ("test", test))})
        print(f"{scene} seed {seed}: test " + ", ".join(f"{k} {v:.4f}" for k, v in per_seed[-1]["test"]["all"].items()))
    summary = {}
    for split in ("train", "test"):
        summary[split] = {part: {row: mean_std([s[split][part][row] for s in per_seed]) for row in ROWS}
                          for part in ("all", "prior_failed")}
        summary[split]["handed_over"] = {other: mean_std([s[split]["handed_over"][other] for s in per_seed])
                                         for other in ("identity", "direct_b")}
        summary[split]["prior_failed_share"] = per_seed[0][split]["prior_failed_share"]
        summary[split]["pixels"] = per_seed[0][split]["pixels"]
    return {"seeds": list(seeds), "per_seed": per_seed, **summary}


LABELS = {"prior": "prior (as shipped)", "identity": "identity", "oracle": "oracle", "direct_b": "B, its own point",
          "best_prior_identity": "best of prior, identity (bound)", "best_prior_direct_b": "best of prior, B (bound)",
          "gate_prior_identity": "learned gate: prior or identity", "gate_prior_direct_b": "learned gate: prior or B"}


def format_markdown(result: dict) -> str:
    lines = ["# B taking over per pixel: what a gate between the prior and another point could gain", "",
             f"`./run ssnrb bench takeover`: the Bake's draft exports, B of size {BAKE_SIZE} on the opaque base "
             f"({result['steps']} steps), {len(result['seeds'])} seed(s) (mean ± std); each gate an MLP "
             f"({GATE_WIDTH}x2, {GATE_STEPS} steps) fitted on the train split. Albedo L1; bounds pick each pixel's "
             "better candidate with the traced target, which no run-time gate has.", "",
             "| scene | row | test, all | test, prior failed | train, all | handed over (test) |",
             "|---|---|---|---|---|---|"]
    for scene, row in result["scenes"].items():
        lines.append(f"| {scene} | glass pixels (test) | {row['test']['pixels']} | "
                     f"{100 * row['test']['prior_failed_share']:.1f} % | {row['train']['pixels']} | |")
        for name in ROWS:
            other = name.removeprefix("gate_prior_")
            handed = ""
            if name.startswith("gate_"):
                share = row["test"]["handed_over"][other]
                handed = f"{100 * share['mean']:.1f} ± {100 * share['std']:.1f} %"
            lines.append(f"| {scene} | {LABELS[name]} | {cell(row['test']['all'][name])} | "
                         f"{cell(row['test']['prior_failed'][name])} | {cell(row['train']['all'][name])} | {handed} |")
    lines += ["", "```json", json.dumps(result["machine"]), "```"]
    return "\n".join(lines) + "\n"


def run(args) -> int:
    scenes = tuple(args.scenes or DEFAULT_SCENES)
    seeds = range(args.seeds or 3)
    steps = args.steps or BAKE_STEPS
    work = Workspace(args.work or DEFAULT_WORK)
    result = {"steps": steps, "seeds": list(seeds), "scenes": {}}
    for scene in scenes:
        result["scenes"][scene] = measure_scene(work, scene, list(seeds), steps)
    result["machine"] = machine_facts()
    write_results(Path(args.out), "takeover", result, format_markdown(result))
    return 0
