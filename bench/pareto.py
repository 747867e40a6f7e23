"""Speed against accuracy: ``python -m ssnrb bench pareto``.

    python -m ssnrb bench pareto [--work bench/work] [--out bench/results] [--steps 500] [--frames 4]

One run, every stage cached in the work folder (bench/workspace.py), so a second call
only re-scores:

1. scene and data: the built-in ``bunny`` scene, the ``draft`` dataset with beauty
   (64², 128 frames, 16 spp) named ``bunny_draft`` (shared with ``bench stability``);
2. rendering baselines (bench/render_baselines.py, a Blender child process): Cycles at
   1..256 spp and EEVEE's screen-space refraction, timed and scored against a 1024-spp
   Cycles reference of the first K test frames, whose images it saves; plus the time of
   EEVEE's G-buffer render (the networks' input), on Mesa llvmpipe here: software GL;
3. training, 2 one-thread workers, equal budgets (steps, batch 4, lr 2e-3, seed 0):
   B for ssnrb, screen, uv at sizes xs, s, m (``run_dir(dataset, f"{method}_{size}_seed0")``,
   the names ``bench stability`` reuses), the CrystalNet-like peer (uv, m,
   ``--architecture crystalnet``: ml/models/peer.py), ONE renderer R (size s) trained on
   ground-truth R-buffers and used for every R-buffer method, and the GlassNet R;
4. scoring on the K frames: R.L1 of each B (ml/eval/rbuffer_metrics), T.L1 / FLIP ... of R's image
   against the *same* 1024-spp reference (ml/eval/image_metrics, display-referred), stage
   times (B, projection+lookup, R at batch 1, torch.inference_mode, warm, median of
   repeats; one torch thread and the machine's default threads), params and FLOPs;
5. the size ladder (ml/train/sizing.choose_rung on each method's val R.L1: the ``--size auto``
   choice), the Pareto fronts in (ms, T.L1) and (ms, FLIP), bench/results/pareto.json
   and pareto.png (bench/pareto_chart.py), the table on stdout and in pareto.md.

Protocol, stated in the JSON notes too: R is trained once on ground-truth R-buffers and
fed each B's predicted R-buffer at scoring (as CrystalNet trains its R), so the points
differ only in B; ml/eval/evaluate.py's Table 1 instead trains R per method. The networks' ms
exclude the G-buffer render (common to all of them; reported on its own).
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

SCENE = "bunny"
DATASET = "bunny_draft"
PRESET = "draft"
METHODS = ("ssnrb", "screen", "uv")
SIZES = ("xs", "s", "m")
PEER = {"name": "crystalnet/m", "method": "uv", "size": "m", "architecture": "crystalnet"}
DEFAULT_STEPS = 500
DEFAULT_FRAMES = 4
BATCH_SIZE = 4
LEARNING_RATE = 2e-3
SEED = 0
RENDERER_SIZE = "s"
TIMING_REPEATS = 10
# EEVEE on llvmpipe: ~12 s a frame at 4 TAA samples, ~19 s at 16 (measured at 64², 2 cores)
EEVEE_TAA_SAMPLES = 4
GBUFFER_REPEATS = 2
PAPER_WIDTH_SIZE = "m"  # CrystalNet's published width (base 32, 4 levels)
RESULT_JSON = "pareto.json"
RESULT_PNG = "pareto.png"
RESULT_MD = "pareto.md"


def run_name(method: str, size: str, seed: int = SEED, architecture: str = "glassnet") -> str:
    """The run folder name shared by the benches (``bench stability`` reuses the glassnet-layout ones)."""
    return f"{method}_{size}_seed{seed}" if architecture == "glassnet" else f"{method}_{size}_{architecture}_seed{seed}"


# -- the Pareto front -------------------------------------------------------------------------

def pareto_front(points: list[dict], x_key: str, y_key: str) -> list[str]:
    """Names of the points not dominated in (x, y), lower better in both; points missing either are left out.

    q dominates p when q is no worse in both and strictly better in one. Ties in both keep both.
    """
    scored = [p for p in points if p.get(x_key) is not None and p.get(y_key) is not None]
    front = []
    for p in scored:
        dominated = any(q[x_key] <= p[x_key] and q[y_key] <= p[y_key] and (q[x_key] < p[x_key] or q[y_key] < p[y_key])
                        for q in scored)
        if not dominated:
            front.append(p)
    return [p["name"] for p in sorted(front, key=lambda p: (p[x_key], p[y_key]))]


def mark_fronts(points: list[dict], x_key: str = "total_ms") -> dict:
    """Set on_front_t_l1 / on_front_flip on every point; returns both fronts (names, fastest first).

    Points with ``realisable`` False (the oracle: it needs the ray-traced target) are shown but
    never on a front: a user cannot run them.
    """
    candidates = [p for p in points if p.get("realisable", True)]
    fronts = {"t_l1": pareto_front(candidates, x_key, "t_l1"), "flip": pareto_front(candidates, x_key, "flip")}
    for point in points:
        point["on_front_t_l1"] = point["name"] in fronts["t_l1"]
        point["on_front_flip"] = point["name"] in fronts["flip"]
    return fronts


# -- stage 3: training ----------------------------------------------------------------------------

def training_jobs(work, data: Path, steps: int, sizes=SIZES, methods=METHODS, peer: bool = True) -> dict:
    """name -> TrainJob / RendererJob, in the order to start them (longest first, R-truth last)."""
    from .workspace import RendererJob, TrainJob

    name = data.name
    common = dict(steps=steps, seed=SEED, batch_size=BATCH_SIZE, lr=LEARNING_RATE)
    jobs = {}
    if peer:
        jobs[PEER["name"]] = TrainJob(data, work.run_dir(name, run_name("uv", PEER["size"],
                                                                        architecture=PEER["architecture"])),
                                      "uv", PEER["size"], extra=("--architecture", PEER["architecture"]), **common)
    for size in sorted(sizes, key=lambda s: -list(SIZES).index(s) if s in SIZES else 0):
        for method in methods:
            jobs[f"{method}/{size}"] = TrainJob(data, work.run_dir(name, run_name(method, size)), method, size,
                                                **common)
    # R takes the direct-light input (train-renderer's default): "_lit" names keep these apart from the runs
    # trained without it
    jobs["glassnet"] = RendererJob(data, work.run_dir(name, run_name("glassnet_lit", RENDERER_SIZE)),
                                   size=RENDERER_SIZE, **common)
    # R on ground-truth R-buffers needs B only for its method (ssnrb: the screen-space lookup); the
    # ssnrb/s run it names starts long before this job, which the 2-worker pool starts last.
    truth_generator = jobs.get(f"ssnrb/{RENDERER_SIZE}") or next(j for k, j in jobs.items() if k.startswith("ssnrb/"))
    jobs["renderer_truth"] = RendererJob(data, work.run_dir(name, f"r_truth_lit_{RENDERER_SIZE}_seed{SEED}"),
                                         generator=truth_generator.out, rbuffer_source="truth", size=RENDERER_SIZE,
                                         **common)
    return jobs


def _train_seconds(run_dir: Path) -> float | None:
    from ..formats.run_folder import read_log

    try:
        entries = [e for e in read_log(run_dir) if e.get("split") == "train" and "seconds" in e]
    except OSError:
        return None
    return entries[-1]["seconds"] if entries else None


# -- stage 4: scoring ---------------------------------------------------------------------------

def _threads(count: int):
    import torch

    class Threads:
        def __enter__(self):
            self.before = torch.get_num_threads()
            torch.set_num_threads(count)

        def __exit__(self, *exc):
            torch.set_num_threads(self.before)

    return Threads()


def score(dataset: Path, generators: dict, renderer_truth: Path, renderer_glassnet: Path | None,
          frame_indices: list[int], references: dict | None = None, timing_threads=(1,),
          repeats: int = TIMING_REPEATS, direct: dict | None = None) -> list[dict]:
    """One point per B (name -> run folder), plus glassnet, identity, analytic and oracle, on the given frames.

    references: dataset frame index -> (H,W,3) linear image (the 1024-spp Cycles render); None
    scores against the dataset's own beauty (tests; the point then says so). direct: frame index ->
    (3,H,W) direct light fed to an R that takes it, in place of the dataset's Cycles pass (EEVEE's).
    """
    import numpy as np
    import torch

    from ..errors import SsnrbError
    from ..formats import contract
    from ..ml.device import for_inference
    from ..ml.models.checkpoint import load_generator, load_renderer
    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.eval.evaluate import Row, rbuffer_result, stage_times
    from ..ml.eval.image_metrics import frame_metrics
    from ..ml.eval.rbuffer_metrics import MaskedMean, evaluate_split, rbuffer_metrics
    from ..ml.models.blocks import parameter_count
    from ..ml.models.renderer import renderer_arguments
    from ..ml.models.inference import generator_arguments
    from ..ml.train.sizing import conv_flops
    from ..ml.data.renderer_frames import RendererFrames

    manifest = contract.read_manifest(dataset)
    split = "test" if contract.frames_of_split(manifest, "test") else "val"
    truth_r = for_inference(load_renderer(renderer_truth))
    frames = RendererFrames(dataset, split, manifest=manifest, with_direct=truth_r.config.use_direct)
    positions = [frames.frame_indices.index(i) for i in frame_indices if i in frames.frame_indices]
    if len(positions) != len(frame_indices):
        raise SsnrbError(f"{dataset}: frames {frame_indices} are not all in its {split} split; re-run the baselines "
                         f"(delete their folder in the work folder)")
    batch = frames.batch(positions)
    if direct is not None:
        batch["direct"] = torch.stack([torch.from_numpy(np.ascontiguousarray(direct[i])) for i in frame_indices])
    val_frames = RefractionFrames(dataset, "val", manifest=manifest) if contract.frames_of_split(manifest, "val") \
        else None
    textures = [t for t in frames.object_textures()]
    bounds = frames.frames.bounds
    if references is not None:
        targets = torch.stack([torch.from_numpy(np.ascontiguousarray(references[i].transpose(2, 0, 1)))
                               for i in frame_indices]).double()
    else:
        targets = batch["beauty"].double()

    rows: list[tuple[str, dict, Row]] = []
    for name, run in generators.items():
        model = for_inference(load_generator(run))
        rows.append((name, {"method": model.config.method, "size": model.config.size,
                            "architecture": getattr(model.config, "architecture", "glassnet"), "kind": "network",
                            "run": str(run)}, Row(model.config.method, Path(run).name, renderer=truth_r,
                                                  generator=model)))
    if renderer_glassnet is not None:
        rows.append(("glassnet", {"method": "glassnet", "size": RENDERER_SIZE, "kind": "network",
                                  "run": str(renderer_glassnet)},
                     Row("glassnet", Path(renderer_glassnet).name, renderer=for_inference(load_renderer(renderer_glassnet)))))
    for reference in ("identity", "analytic", "oracle"):  # analytic: the image-space prior, no weights
        rows.append((reference, {"method": reference, "kind": "reference", "realisable": reference != "oracle"},
                     Row(reference, f"R of {Path(renderer_truth).name}", renderer=truth_r, reference=reference)))

    points = []
    one = {k: v[:1] for k, v in batch.items()}
    with torch.inference_mode():
        for name, info, row in rows:
            point = {"name": name, **info}
            rbuffer = rbuffer_result(row, batch, bounds, textures)
            accumulators: dict[str, MaskedMean] = {}
            if rbuffer is not None:
                rbuffer_metrics(row.reference or row.method, rbuffer, batch, accumulators, textures, bounds)
            point["r_l1"] = accumulators["r_l1"].value() if "r_l1" in accumulators else None
            point["r_albedo_l1"] = accumulators["albedo_l1"].value() if "albedo_l1" in accumulators else None
            if row.generator is not None and val_frames is not None:
                point["val_r_l1"] = evaluate_split(row.generator, val_frames).get("r_l1")
            images = row.renderer(**renderer_arguments(row.renderer.config, batch,
                                                       rbuffer["rbuffer_texture"] if rbuffer is not None else None))
            per_frame: dict[str, list[float]] = {}
            for i in range(len(positions)):
                values = frame_metrics(targets[i], images[i].double(), batch["glass_mask"][i])
                for key, value in values.items():
                    if value is not None:
                        per_frame.setdefault(key, []).append(value)
            point.update({key: float(np.mean(v)) for key, v in per_frame.items()})
            # size and cost
            b_inputs = generator_arguments(row.generator, one) if row.generator is not None else ()
            r_rbuffer = rbuffer_result(row, one, bounds, textures)
            r_arguments = renderer_arguments(row.renderer.config, one,
                                             r_rbuffer["rbuffer_texture"] if r_rbuffer is not None else None)
            parameters = {"b": parameter_count(row.generator) if row.generator is not None else 0,
                          "r": parameter_count(row.renderer)}
            flops = {"b": conv_flops(row.generator, *b_inputs) if row.generator is not None else 0,
                     "r": conv_flops(row.renderer, **r_arguments)}
            point["parameters"] = {**parameters, "total": parameters["b"] + parameters["r"]}
            point["gflops"] = {k: round(v / 1e9, 4) for k, v in {**flops, "total": sum(flops.values())}.items()}
            point["ms"] = {}
            for threads in timing_threads:
                with _threads(threads):
                    times = stage_times(row, one, bounds, textures, repeats)
                stages = {"b": times["ms_b"], "lookup": times["ms_lookup"], "r": times["ms_r"]}
                stages = {k: (round(v, 3) if v is not None else None) for k, v in stages.items()}
                stages["total"] = round(sum(v for v in stages.values() if v is not None), 3)
                point["ms"][f"threads_{threads}"] = stages
            if references is None:
                point["reference"] = "the dataset's beauty (no high-spp reference given)"
            points.append(point)
    return points


# -- stage 5: ladder, front, files ---------------------------------------------------------------

def size_ladders(points: list[dict], methods=METHODS, timing_key: str = "threads_1") -> dict:
    """Per method: the rungs (val R.L1, params, FLOPs, ms) and ml/train/sizing.choose_rung's pick, with its
    speed-up vs m."""
    from ..ml.train.sizing import TOLERANCE, choose_rung

    ladders = {}
    for method in methods:
        rungs = [{"size": p["size"], "val_r_l1": p.get("val_r_l1"), "test_r_l1": p.get("r_l1"),
                  "parameters": p["parameters"]["b"], "gflops": p["gflops"]["b"],
                  "ms_b": p["ms"][timing_key]["b"], "ms_total": p["ms"][timing_key]["total"],
                  "t_l1": p.get("t_l1"), "flip": p.get("flip")}
                 for p in points if p.get("kind") == "network" and p.get("method") == method
                 and p.get("architecture", "glassnet") == "glassnet"]
        if not rungs or all(r["val_r_l1"] is None for r in rungs):
            continue
        chosen = choose_rung(rungs, TOLERANCE)
        best = min(r["val_r_l1"] for r in rungs if r["val_r_l1"] is not None)
        for rung in rungs:
            rung["chosen"] = rung is chosen
            rung["vs_best"] = round(rung["val_r_l1"] / best - 1.0, 4) if rung["val_r_l1"] is not None else None
        ladder = {"tolerance": TOLERANCE, "timing": timing_key, "chosen": chosen["size"], "rungs": rungs}
        paper = next((r for r in rungs if r["size"] == PAPER_WIDTH_SIZE), None)
        if paper is not None:
            ladder["vs_paper_width"] = {
                "paper_width_size": PAPER_WIDTH_SIZE,
                "speedup_b": round(paper["ms_b"] / chosen["ms_b"], 2),
                "speedup_total": round(paper["ms_total"] / chosen["ms_total"], 2),
                "flops_ratio_b": round(paper["gflops"] / chosen["gflops"], 2) if chosen["gflops"] else None,
                "parameter_ratio_b": round(paper["parameters"] / chosen["parameters"], 2),
                "val_r_l1_chosen": chosen["val_r_l1"], "val_r_l1_paper_width": paper["val_r_l1"],
                "val_r_l1_change_vs_paper_width": round(chosen["val_r_l1"] / paper["val_r_l1"] - 1.0, 4)}
        ladders[method] = ladder
    return ladders


def baseline_points(baselines: dict) -> list[dict]:
    points = []
    for name, values in baselines.get("methods", {}).items():
        point = {"name": name, "method": "eevee" if name.startswith("eevee") else "cycles",
                 "kind": "render", "total_ms": values["ms_per_frame"],
                 **{k: v for k, v in values.items() if k != "ms_per_frame"}}
        if name.startswith("cycles_"):
            point["spp"] = int(name.split("_")[1].removesuffix("spp"))
        elif name in baselines.get("eevee_best_settings", {}):  # bench eevee's best setting
            point["settings"] = baselines["eevee_best_settings"][name]
            point["taa_samples"] = point["settings"]["taa"]
        else:
            point["taa_samples"] = baselines.get("eevee_taa_samples")
        points.append(point)
    return points


def assemble(network_points: list[dict], baselines: dict, budgets: dict, stage_seconds: dict,
             timing_threads, front_timing: str, extra_notes=()) -> dict:
    import torch

    for point in network_points:
        point["total_ms"] = point["ms"][front_timing]["total"]
    points = network_points + baseline_points(baselines)
    fronts = mark_fronts(points)
    ladders = size_ladders(network_points)
    notes = [
        "protocol: ONE renderer R (size s) trained on ground-truth R-buffers (the ssnrb screen-space lookup at the "
        "traced target) serves every R-buffer method (ssnrb, screen, uv, crystalnet, identity, oracle): at scoring "
        "it gets each B's predicted R-buffer, so the points differ only in B (CrystalNet, too, trains its R on "
        "ground-truth R-buffers); ml/eval/evaluate.py's Table 1 trains R per method. glassnet: its own R, no R-buffer",
        "accuracy: T.L1, FLIP (and L1, SSIM, T.SSIM, T.Amp) of R's image against a 1024-spp Cycles render of the same "
        "frame (bench/render_baselines.py saves it), display-referred as ml/eval/image_metrics; R.L1 "
        "(ml/eval/rbuffer_metrics) on the "
        "same frames, val_r_l1 on the val split (the --size auto criterion)",
        f"speed: ms per frame at batch 1, torch.inference_mode, warm, median of {budgets['timing_repeats']} repeats "
        f"in this process; stages b (B), lookup (projection + texture lookup), r (R); total = their sum; threads_N = "
        f"N torch threads. The fronts and the chart use {front_timing}, while Cycles and EEVEE render with all cores "
        "(Blender's own threads): wall time of one render, median over the frames",
        "the networks' ms exclude the G-buffer render they need as input, common to all of them: "
        "gbuffer_ms_per_frame (EEVEE on this machine's OpenGL; on a CPU-only machine that is Mesa llvmpipe, "
        "software GL, not comparable to a GPU rasteriser)",
        "oracle: needs the ray-traced target, so it is not realisable at run time: shown, never on a front; "
        "its ms is R's alone",
        "crystalnet/m: the peer (ml/models/peer.py), CrystalNet's published widths (base 32, 4 levels, three decoders: UV, "
        "object index, and normalised world position at weight 2 in place of CrystalNet's refracted normal, which "
        "our dataset lacks)",
        "R.L1 of uv and crystalnet is against the object texture at the traced UV, that of the screen-space "
        "methods against the screen texture at the traced point's projection (ml/eval/rbuffer_metrics): "
        "compare T.L1/FLIP "
        "across methods, R.L1 within a method",
        "size ladder: the rungs are the ssnrb (screen, uv) B of sizes xs/s/m trained with equal step budgets; "
        "ml/train/sizing.choose_rung keeps the smallest rung within 5 % of the best val R.L1; speed-up = "
        "paper-width (m) "
        "ms / chosen ms",
        *extra_notes,
    ]
    return {
        "what": "speed against accuracy on the bunny draft dataset: B methods x sizes, the CrystalNet-like peer, "
                "GlassNet, references, Cycles 1..256 spp and EEVEE screen-space refraction",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version(), "platform": platform.platform()},
        "torch": torch.__version__, "timing_threads": list(timing_threads), "front_timing": front_timing,
        "budgets": budgets, "stage_seconds": stage_seconds,
        "gbuffer_ms_per_frame": baselines.get("gbuffer_ms_per_frame"),
        "baselines": {k: v for k, v in baselines.items() if k != "methods"},
        "points": points, "fronts": fronts, "size_ladder": ladders,
        "size_auto": ladders.get("ssnrb"), "notes": notes,
    }


def format_table(result: dict) -> str:
    threads = [f"threads_{t}" for t in result["timing_threads"]]

    def cell(value, fmt="{:.4f}"):
        return fmt.format(value) if value is not None else "-"

    header = ["point", "params", "GFLOP", "B ms", "lookup ms", "R ms"] + [f"total ms ({t})" for t in threads] + \
             ["R.L1", "val R.L1", "T.L1", "FLIP", "front T.L1/FLIP"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for p in result["points"]:
        ms = p.get("ms", {}).get(result["front_timing"], {})
        totals = [cell(p["ms"][t]["total"], "{:.1f}") if "ms" in p else cell(p["total_ms"], "{:.1f}")
                  for t in threads]
        lines.append("| " + " | ".join([
            p["name"], cell(p.get("parameters", {}).get("total"), "{:,}"), cell(p.get("gflops", {}).get("total"),
                                                                                 "{:.3f}"),
            cell(ms.get("b"), "{:.2f}"), cell(ms.get("lookup"), "{:.2f}"), cell(ms.get("r"), "{:.2f}"), *totals,
            cell(p.get("r_l1")), cell(p.get("val_r_l1")), cell(p.get("t_l1")), cell(p.get("flip")),
            f"{'*' if p['on_front_t_l1'] else ' '}/{'*' if p['on_front_flip'] else ' '}"]) + " |")
    lines.append(f"G-buffer render (EEVEE, software GL here): {cell(result['gbuffer_ms_per_frame'], '{:.0f}')} ms/frame")
    for method, ladder in result["size_ladder"].items():
        rungs = ", ".join(f"{r['size']}{'*' if r['chosen'] else ''} {cell(r['val_r_l1'])} ({r['vs_best']:+.1%})"
                          for r in ladder["rungs"])
        line = f"size ladder {method} (val R.L1): {rungs}; auto -> {ladder['chosen']}"
        if "vs_paper_width" in ladder:
            vs = ladder["vs_paper_width"]
            line += (f", B {vs['speedup_b']:.2f}x / total {vs['speedup_total']:.2f}x faster than m "
                     f"(val R.L1 {vs['val_r_l1_change_vs_paper_width']:+.1%} vs m)")
        lines.append(line)
    lines.append(f"front (ms, T.L1): {' -> '.join(result['fronts']['t_l1'])}")
    lines.append(f"front (ms, FLIP): {' -> '.join(result['fronts']['flip'])}")
    return "\n".join(lines)


# -- the bench --------------------------------------------------------------------------------

def _load_references(folder: Path, baselines: dict) -> dict:
    from ..formats.exr import read_exr
    import numpy as np

    images = {}
    for index, relative in baselines["references"].items():
        channels = read_exr(folder / relative)
        images[int(index)] = np.stack([channels[c] for c in "RGB"], axis=-1)
    return images


def _baselines(work, blend: Path, data: Path, frames: int, taa_samples: int,
               eevee_best: dict | None = None) -> tuple[dict, Path]:
    """render_baselines in a Blender child process, cached in the work folder (same frames, same dataset, same
    extra EEVEE rows: ``eevee_best``, bench/eevee_sweep.best_settings)."""
    import json

    from ..formats import contract
    from .render_baselines import RESULT_FILE
    from .workspace import run_logged

    folder = work.root / "baselines" / data.name
    path = folder / RESULT_FILE
    manifest = contract.read_manifest(data)
    if path.is_file():
        cached = json.loads(path.read_text(encoding="utf-8"))
        if (len(cached.get("frames", [])) == frames and cached.get("eevee_taa_samples") == taa_samples
                and cached.get("content_hash") == manifest["scene"].get("content_hash")
                and (eevee_best is None or cached.get("eevee_best_settings") == eevee_best)
                and all((folder / r).is_file() for r in cached.get("references", {}).values())):
            return cached, folder
    work.progress(f"baselines {data.name} ({frames} frames)")
    command = [sys.executable, "-m", "ssnrb.bench.render_baselines", str(blend), str(data), "--frames", str(frames),
               "--out", str(folder), "--taa-samples", str(taa_samples), "--gbuffer-repeats", str(GBUFFER_REPEATS)]
    if eevee_best:
        command += ["--eevee-best", json.dumps(eevee_best)]
    run_logged(command, folder.parent / f"{data.name}.log", threads=os.cpu_count() or 2)
    return json.loads(path.read_text(encoding="utf-8")), folder


def bench_pareto(work_root=None, out="bench/results", steps: int = DEFAULT_STEPS, frames: int = DEFAULT_FRAMES,
                 workers: int = 2, taa_samples: int = EEVEE_TAA_SAMPLES, progress=print) -> dict:

    from ..errors import SsnrbError
    from ..formats import contract
    from .pareto_chart import draw
    from .workspace import DEFAULT_WORK, Workspace

    if steps < 1 or frames < 1:
        raise SsnrbError(f"bench pareto: --steps and --frames must be positive (got {steps}, {frames})")
    started = time.monotonic()
    stage_seconds = {}

    def stage(name, since):
        stage_seconds[name] = round(time.monotonic() - since, 1)
        progress(f"[{time.monotonic() - started:.0f} s] {name} done in {stage_seconds[name]:.0f} s")
        return time.monotonic()

    work = Workspace(work_root or DEFAULT_WORK, workers=workers, progress=progress)
    t = time.monotonic()
    blend = work.scene(SCENE)
    data = work.dataset(blend, DATASET, PRESET)
    t = stage("scene_and_dataset", t)
    from .eevee_sweep import best_settings

    baselines, baselines_folder = _baselines(work, blend, data, frames, taa_samples, best_settings(out))
    references = _load_references(baselines_folder, baselines)
    t = stage("render_baselines", t)
    jobs = training_jobs(work, data, steps)
    work.train(list(jobs.values()))
    t = stage("training", t)

    generators = {name: job.out for name, job in jobs.items() if "/" in name}
    timing_threads = tuple(sorted({1, os.cpu_count() or 1}))  # one thread, and torch's default (all cores)
    points = score(data, generators, jobs["renderer_truth"].out, jobs["glassnet"].out, baselines["frames"],
                   references, timing_threads=timing_threads)
    t = stage("scoring", t)
    for point in points:
        job = jobs.get(point["name"])
        if job is not None:
            point["train_seconds"] = _train_seconds(job.out)
    train_seconds = {name: _train_seconds(job.out) for name, job in jobs.items()}
    budgets = {"steps_per_network": steps, "batch_size": BATCH_SIZE, "lr": LEARNING_RATE, "seed": SEED,
               "renderer_size": RENDERER_SIZE, "renderer_steps": steps, "training_workers": workers,
               "training_threads_per_worker": 1, "frames_scored": len(baselines["frames"]),
               "timing_repeats": TIMING_REPEATS, "eevee_taa_samples": taa_samples,
               "cycles_reference_spp": baselines.get("reference_spp"), "train_seconds": train_seconds,
               "dataset": {"path": str(data), "preset": PRESET, **contract.read_manifest(data)["settings"]}}
    # one thread: robust on a shared machine, where N threads of small convolutions oversubscribe the cores
    front_timing = "threads_1"
    result = assemble(points, baselines, budgets, stage_seconds, timing_threads, front_timing)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    draw(result, out_dir / RESULT_PNG)
    stage_seconds["chart"] = round(time.monotonic() - t, 1)
    stage_seconds["total"] = round(time.monotonic() - started, 1)
    result["files"] = {"json": str(out_dir / RESULT_JSON), "png": str(out_dir / RESULT_PNG),
                       "table": str(out_dir / RESULT_MD)}
    contract.atomic_write_json(out_dir / RESULT_JSON, result)
    contract.atomic_write_text(out_dir / RESULT_MD, format_table(result) + "\n\n" + "\n".join(
        f"- {note}" for note in result["notes"]) + "\n")
    return result


def run(args) -> int:
    """The CLI's ``bench pareto``."""
    result = bench_pareto(getattr(args, "work", None), args.out, getattr(args, "steps", None) or DEFAULT_STEPS,
                          getattr(args, "frames", None) or DEFAULT_FRAMES)
    print(format_table(result))
    print(f"stage seconds: {result['stage_seconds']}")
    print(f"results: {', '.join(result['files'].values())}")
    return 0
