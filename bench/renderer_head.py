"""R's output form: the factored head (textures times predicted shading) against the direct one.

    python -m ssnrb bench renderer [--steps 500] [--seeds 3]

On the bunny draft dataset (shared with ``bench pareto`` in bench/work), for each head of
ml/models/renderer.py and seeds 0..n-1: R trained on ground-truth R-buffers (size s, batch 4,
lr 2e-3, equal step budgets) and the GlassNet R (no R-buffer). Each is scored as ``bench
pareto`` scores (bench/pareto.score) on the same test frames against the same 1024-spp Cycles
reference: the truth-trained R fed the oracle, identity and analytic R-buffers and the
R-buffers of ssnrb on the analytic base (seed 0 of ``bench base``); whole-image L1 and FLIP,
and the glass-only T.L1. Cycles at 1 and 4 spp, from the same baselines, are the bar.
Direct light (the paper feeds R the rasteriser's): the factored R trained with the exported
direct-light pass (Cycles' Diffuse Direct, train-renderer's default since), scored with that pass and
with EEVEE's, rendered for the same frames as the preview renders its buffers (the input a
preview would have). Writes bench/results/renderer_head.{json,md}.
"""

from __future__ import annotations

import sys
import time

from ..vocabulary import RENDERER_HEADS
from .stats import cell, machine_facts, mean_std, write_results

DATASET = "bunny_draft"
SIZE = "s"
BATCH_SIZE, LEARNING_RATE = 4, 2e-3
DEFAULT_STEPS = 500
DEFAULT_SEEDS = 3
B_RUN = "ssnrb_analytic_s_seed0"  # bench base's ssnrb on the analytic base, seed 0
METRICS = ("l1", "t_l1", "flip", "ssim", "t_ssim")
DIRECT = "factored+direct"  # the factored head with the direct-light input
DIRECT_MARK = "EEVEE_DIRECT "
BARS = ("cycles_1spp", "cycles_4spp", "cycles_16spp", "eevee_ssr")


def run_bench(work_root=None, out="bench/results", steps: int = DEFAULT_STEPS, seeds: int = DEFAULT_SEEDS,
              workers: int = 2, progress=print) -> dict:
    import torch

    from . import pareto
    from .workspace import DEFAULT_WORK, RendererJob, TrainJob, Workspace

    torch.set_num_threads(1)
    started = time.monotonic()
    work = Workspace(work_root or DEFAULT_WORK, workers=workers, progress=progress)
    blend = work.scene(pareto.SCENE)
    data = work.dataset(blend, DATASET, pareto.PRESET)
    baselines, folder = pareto._baselines(work, blend, data, pareto.DEFAULT_FRAMES, pareto.EEVEE_TAA_SAMPLES)
    references = pareto._load_references(folder, baselines)
    generator = TrainJob(data, work.run_dir(DATASET, B_RUN), "ssnrb", SIZE, steps=steps, seed=0,
                         batch_size=BATCH_SIZE, lr=LEARNING_RATE, extra=("--base", "analytic"))
    jobs = {}
    common = dict(steps=steps, size=SIZE, batch_size=BATCH_SIZE, lr=LEARNING_RATE)
    for head in RENDERER_HEADS:
        for seed in range(seeds):
            jobs[(head, "truth", seed)] = RendererJob(
                data, work.run_dir(DATASET, f"r_truth_{head}_{SIZE}_seed{seed}"), generator=generator.out,
                rbuffer_source="truth", seed=seed, extra=("--head", head, "--no-direct"), **common)
            jobs[(head, "glassnet", seed)] = RendererJob(
                data, work.run_dir(DATASET, f"glassnet_{head}_{SIZE}_seed{seed}"), seed=seed,
                extra=("--head", head, "--no-direct"), **common)
    for seed in range(seeds):
        jobs[(DIRECT, "truth", seed)] = RendererJob(
            data, work.run_dir(DATASET, f"r_truth_factored_direct_{SIZE}_seed{seed}"), generator=generator.out,
            rbuffer_source="truth", seed=seed, extra=("--head", "factored"), **common)
    t = time.monotonic()
    work.train([generator])
    work.train(list(jobs.values()))
    train_seconds = round(time.monotonic() - t, 1)

    progress("EEVEE's direct light of the scored frames")
    eevee_direct = _eevee_direct(blend, data, baselines["frames"])
    progress("score")
    collected: dict = {}
    variants = [(head, head, None) for head in RENDERER_HEADS]
    variants += [(DIRECT, f"{DIRECT} (Cycles pass)", None), (DIRECT, f"{DIRECT} (EEVEE pass)", eevee_direct)]
    for head, label, direct in variants:
        for seed in range(seeds):
            glassnet = jobs[(head, "glassnet", seed)].out if (head, "glassnet", seed) in jobs else None
            points = pareto.score(data, {"ssnrb-analytic": generator.out}, jobs[(head, "truth", seed)].out,
                                  glassnet, baselines["frames"], references, timing_threads=(1,), repeats=5,
                                  direct=direct)
            for point in points:
                if point["name"] == "ssnrb-analytic" or point["kind"] == "reference" or point["name"] == "glassnet":
                    empty = {m: [] for m in METRICS + ("ms_r",)}
                    entry = collected.setdefault(label, {}).setdefault(point["name"], empty)
                    for metric in METRICS:
                        entry[metric].append(point.get(metric))
                    entry["ms_r"].append(point["ms"]["threads_1"]["r"])
    table = {head: {name: {metric: mean_std(values) for metric, values in entry.items()}
                    for name, entry in rows.items()} for head, rows in collected.items()}
    bars = {name: {metric: baselines["methods"][name].get(metric) for metric in METRICS}
            for name in BARS if name in baselines.get("methods", {})}
    result = {"what": __doc__.split("\n\n")[1], "steps": steps, "seeds": seeds, "size": SIZE,
              "batch_size": BATCH_SIZE, "lr": LEARNING_RATE, "frames": baselines["frames"],
              "reference_spp": baselines.get("reference_spp"), "table": table, "bars": bars,
              "train_seconds": train_seconds, "total_seconds": round(time.monotonic() - started, 1),
              "machine": machine_facts(torch_threads_per_run=1, workers=workers)}
    write_results(out, "renderer_head", result, format_markdown(result))
    return result


def _eevee_direct(blend, data, frames: list[int]) -> dict:
    """frame index -> (3,H,W) EEVEE direct light of that test frame, rendered in a bpy child process."""
    import base64
    import io

    import numpy as np

    from .workspace import child_result

    encoded = child_result(__name__, [blend, data, *frames], DIRECT_MARK, "the EEVEE direct-light Blender process")
    arrays = np.load(io.BytesIO(base64.b64decode(encoded)))
    return {int(name): arrays[name] for name in arrays.files}


def _eevee_direct_child(blend: str, dataset: str, frames: list[int]) -> None:
    """The preview's EEVEE buffers (render.FrameRenderer.render_preview) of each frame's state; prints the
    direct light of each as base64 npz."""
    import base64
    import io
    import json

    import numpy as np

    from ..formats import contract
    from ..ssnrb_addon import apply_state, blender_compat, render_modes, roles as roles_module
    from .. import ensure_registered
    from ..ssnrb_addon.render import FrameRenderer, RenderJob
    from ..ssnrb_addon.sampling import sample_state
    from ..ssnrb_addon.scene_file import open_scene
    from ..ssnrb_addon.scratch import Scratch

    ensure_registered()
    manifest = contract.read_manifest(dataset)
    scene, _ = open_scene(blend, inside_blender=False)
    roles = roles_module.gather_roles(scene)
    resolution = manifest["settings"]["resolution"]
    direct = {}
    with Scratch() as scratch:
        apply_state.remember_transforms(scratch, scene, roles)
        render_modes.instrument_objects(scratch, scene, roles, [0.0, 0.0, 0.0])
        render_modes.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, roles, RenderJob(resolution, 1, 1, False, False,
                                                                   engine=blender_compat.EEVEE_ENGINE), [0.0, 0.0, 0.0])
        for index in frames:
            apply_state.apply_state(scene, roles, sample_state(roles.variation, manifest["settings"]["base_seed"],
                                                               index))
            gbuffer, _ = renderer.render_preview(compare=False, samples=1)
            direct[str(index)] = np.stack([gbuffer[f"direct.{c}"] for c in contract.RGB]).astype(np.float32)
    buffer = io.BytesIO()
    np.savez(buffer, **direct)
    print(DIRECT_MARK + json.dumps(base64.b64encode(buffer.getvalue()).decode()), flush=True)


def format_markdown(result: dict) -> str:
    lines = ["# R's output form: factored against direct", "",
             f"Written by `python -m ssnrb bench renderer` (bench/renderer_head.py). {result['seeds']} seeds, "
             f"{result['steps']} steps, size {result['size']}, batch {result['batch_size']}, lr {result['lr']}; "
             f"bunny draft (64x64), test frames {result['frames']} against a {result['reference_spp']}-spp Cycles "
             f"reference; display-referred, mean ± std over seeds. Rows: the R-buffer R is fed (oracle = the "
             f"ray-traced target; ssnrb-analytic = B's prediction); glassnet has its own R.", "",
             "| head | R-buffer | L1 | T.L1 | FLIP | SSIM | T.SSIM | R ms |", "|---|---|---|---|---|---|---|---|"]
    for head, rows in result["table"].items():
        for name, row in rows.items():
            lines.append(f"| {head} | {name} | " + " | ".join(cell(row[m]) for m in METRICS)
                         + f" | {cell(row['ms_r'])} |")
    for name, row in result["bars"].items():
        lines.append(f"| - | {name} | " + " | ".join(cell(row.get(m)) for m in METRICS) + " | - |")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(args.work, args.out, steps=args.steps or DEFAULT_STEPS,
                       seeds=getattr(args, "seeds", None) or DEFAULT_SEEDS)
    print(format_markdown(result))
    return 0


if __name__ == "__main__":
    _eevee_direct_child(sys.argv[1], sys.argv[2], [int(i) for i in sys.argv[3:]])
