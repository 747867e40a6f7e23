"""The preview's compute per stage at the sizes artists render, and what a lower internal resolution costs.

    python -m ssnrb bench stages [--work bench/work] [--out bench/results]   -> stage_speed.{json,md}

Three parts, all on this machine's 2 cores:

- **Stages by resolution.** 256², 512², 1024² and 1920x1080 frames of tests/synthetic_dataset.py's
  two glass spheres (made in seconds at any size and aspect). For internal-resolution factors 1, 2
  and 4 the stages the preview runs (Blender side: numpy and onnxruntime, no torch): the analytic
  prior (image_space/analytic_prior.py) as the preview traces it (on a sample grid from 1280 px,
  trace_every_for; every pixel traced is timed too); B (the trained run below, its ONNX in
  onnxruntime) on every factor-th pixel, its offset from the prior upsampled inside the glass
  (image_space/upsample.py), the W2S projection and lookup (ssnrb_addon/numpy_rbuffer.py), all three
  timed by onnx_inference.predict_rbuffer itself; and the glass shading (ssnrb_addon/preview.shade_glass:
  Fresnel, tint, the blurred refraction, the reflection ray's march) at full resolution. Warm, median of
  repeats, in a fresh process that never imports torch, as Blender's.
- **Accuracy by factor** on a 256-px dataset exported for this (the bunny template, 40 frames,
  its 4 test frames scored): R.L1 and albedo L1 of the prior and of B, each factor's upsampled
  R-buffer against the same full-resolution ray-traced targets (bench/upsample.py's path).
- **The preview at the scene's own size.** The Preview button's call (run_preview) on the bunny
  scene set to 1920x1080, in a fresh Blender process, twice without the EEVEE comparison at 1 EEVEE
  sample; the second click's stages (the first compiles EEVEE's shaders).

B: size s on the analytic base, trained on the 256-px dataset with 128-px crops for TRAIN_STEPS
steps (about 15 minutes on one core here; made in bench/work if missing).
"""

from __future__ import annotations

import json
import time

from .stats import machine_facts, median_ms, write_results

SIZES = ((256, 256), (512, 512), (1024, 1024), (1920, 1080))
FACTORS = (1, 2, 4)
REPEATS = {256: 5, 512: 3, 1024: 2, 1920: 2}
THREADS = 2
DATASET, RESOLUTION, FRAMES = "bunny_256", 256, 40
RUN, TRAIN_STEPS = "ssnrb_analytic_s_seed0", 880
SCENE_SIZE = (1920, 1080)
CHILD_MARK = "STAGE_PREVIEW "
STAGES_MARK = "STAGE_ROWS "
B_ROW = "B (ssnrb-analytic/s)"
B_OFFSET_ROW = "B's offset at 1/factor over the full-resolution prior"


def _stages(inputs: dict, channels: dict, camera: dict, bounds, network, factor: int, repeats: int) -> dict:
    """ms of each preview stage on one frame with B at 1/``factor`` resolution, as the preview runs them: the prior
    at full resolution, then onnx_inference.predict_rbuffer (B on the point-sampled inputs, its offset upsampled
    inside the glass, projection and lookup; its own timings, medians over ``repeats``), then the shading."""
    import numpy as np

    from ..image_space.analytic_prior import FrameTables, prior_channels, trace_every_for
    from ..ssnrb_addon.glass_shading import GlassOptics, WorldMap
    from ..ssnrb_addon.onnx_inference import predict_rbuffer
    from ..ssnrb_addon.preview import shade_glass

    def timed(call):
        return round(median_ms(call, repeats, warmup=1), 1)

    every = trace_every_for(*inputs["glass_mask"].shape[-2:])  # as the preview traces it
    stages = {"prior": timed(lambda: prior_channels(inputs, bounds, trace_every=every))}  # its tables built each call
    tables = FrameTables(inputs, bounds)  # as the preview: the shading's mirrored rays reuse the prior's tables
    prior = prior_channels(inputs, bounds, tables=tables, trace_every=every)
    runs = [predict_rbuffer(network, inputs, prior=prior, factor=factor) for _ in range(repeats + 1)][1:]
    for name, key in (("b", "B"), ("upsample", "upsampling"), ("lookup", "projection + lookup")):
        stages[name] = round(float(np.median([run["milliseconds"].get(key, 0.0) for run in runs])), 1)
    points = runs[-1]["coordinates"]
    lit = np.ascontiguousarray(inputs["screen"].transpose(1, 2, 0))
    optics = [GlassOptics(ior=1.5)] * inputs["glass"].shape[0]
    world = WorldMap(colour=(0.4, 0.6, 0.9))
    stages["shading"] = timed(lambda: shade_glass(channels, inputs, camera, points, lit, optics, world, bounds,
                                                    tables=tables))
    stages["total"] = round(sum(stages.values()), 1)
    stages["trace_every"] = every
    if every > 1:  # what tracing every glass pixel would cost instead
        stages["prior_every_pixel"] = timed(lambda: prior_channels(inputs, bounds))
    return stages


def _by_resolution(network, progress) -> list:
    """The first table's rows; run in a child process that never imports torch, as Blender's (a process that has
    imported torch runs the same numpy prior slower on this machine)."""
    import numpy as np

    from . import prior_speed
    from .workspace import tests_module

    synthetic = tests_module("synthetic_dataset")
    rows = []
    for width, height in SIZES:
        channels, _, meta, _ = synthetic.render_frame(synthetic.frame_state(0, 0, synthetic.DEFAULT_SPHERES),
                                                      width, 1, height)
        channels = {k: v.astype(np.float32) for k, v in channels.items()}
        inputs, bounds = prior_speed._frame(width, height)
        glass = int((inputs["glass_mask"] > 0.5).sum())
        for factor in FACTORS:
            progress(f"stages at {width}x{height}, factor {factor}")
            stages = _stages(inputs, channels, {"view": meta["camera"]["view"]}, bounds, network, factor,
                             REPEATS[width])
            rows.append({"width": width, "height": height, "glass_pixels": glass, "factor": factor, **stages})
            print(rows[-1], flush=True)
    return rows


def _accuracy(data, run, progress) -> dict:
    import torch

    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.eval.rbuffer_metrics import MaskedMean, rbuffer_metrics
    from ..ml.models.checkpoint import load_generator
    from .upsample import _rbuffer

    frames = RefractionFrames(data, "test")
    bounds, textures = frames.bounds, frames.object_textures()
    model = load_generator(run).eval()
    rows = {"analytic prior": lambda batch, factor: _rbuffer("analytic", None, batch, bounds, textures, factor),
            B_ROW: lambda batch, factor: _rbuffer(B_ROW, model, batch, bounds, textures, factor),
            B_OFFSET_ROW: lambda batch, factor: _offset_upsampled(model, batch, bounds, textures, factor,
                                                                  offsets if factor == 1 else None)}
    table = {}
    offsets = []  # B's mean offset from the prior per batch, from the offset row at factor 1
    torch.set_num_threads(THREADS)
    with torch.inference_mode():
        for name, rbuffer in rows.items():
            for factor in FACTORS:
                progress(f"accuracy of {name} at factor {factor}")
                accumulators: dict[str, MaskedMean] = {}
                for start in range(0, len(frames), 2):
                    batch = {k: v for k, v in frames.batch(range(start, min(start + 2, len(frames)))).items()
                             if k != "prior"}
                    rbuffer_metrics("ssnrb", rbuffer(batch, factor), batch, accumulators, textures, bounds)
                table.setdefault(name, {})[str(factor)] = {"r_l1": accumulators["r_l1"].value(),
                                                           "albedo_l1": accumulators["albedo_l1"].value()}
    reference = table[B_ROW]["1"]["r_l1"]
    for by_factor in table.values():
        for cell in by_factor.values():
            cell["r_l1_vs_full_resolution_b"] = cell["r_l1"] / reference - 1.0
    return {"frames": frames.frame_indices, "table": table, "b_offset_mean": sum(offsets) / len(offsets)}


def _offset_upsampled(model, batch, bounds, textures, factor, offsets: list | None = None):
    """B on every factor-th pixel, its offset from the prior there upsampled and added to the full-resolution
    prior: B's cost falls with the factor, the prior's does not. ``offsets``: where given, the mean length over
    the glass pixels of B's offset (in the normalised box, side 2) is appended to it."""
    from ..formats.refraction_prior import PRIOR_POSITION
    from ..ml.models.inference import generator_output, model_bounds, rbuffer_from_output
    from ..ml.refraction.prior import prior_channels
    from ..ml.refraction.upsample import glass_guide, guided_upsample, point_sampled

    full_prior = prior_channels(batch, bounds)
    low = point_sampled({**batch, "prior": full_prior}, factor)  # the full-resolution prior's samples, as the preview
    offset = generator_output(model, low).float()[:, :3] - low["prior"][:, PRIOR_POSITION]
    if offsets is not None:
        glass = low["glass_mask"][:, 0] > 0.5
        offsets.append(float(offset.norm(dim=1)[glass].mean()))
    position = full_prior[:, PRIOR_POSITION] + guided_upsample(offset, glass_guide(batch["glass"]), factor)
    return rbuffer_from_output("ssnrb", position, batch, model_bounds(model) or bounds, textures)


def _stages_child(onnx_path: str) -> None:
    """In a fresh process without torch: the stages by resolution; prints STAGES_MARK + JSON."""
    import sys

    from ..ssnrb_addon.onnx_inference import open_network

    rows = _by_resolution(open_network(onnx_path, threads=THREADS), lambda message: print(message, flush=True))
    print(STAGES_MARK + json.dumps({"rows": rows, "torch_imported": "torch" in sys.modules}), flush=True)


def _child(blend: str, run: str, width: int, height: int) -> None:
    """In a fresh process: two previews of the bunny scene at width x height; prints CHILD_MARK + JSON."""
    from ..ssnrb_addon.preview import run_preview
    from ..ssnrb_addon.scene_file import open_scene

    scene, _ = open_scene(blend, False)
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = width, height, 100
    clicks = []
    for _ in range(2):
        start = time.perf_counter()
        result = run_preview(scene, run, to_images=True, compare=False, samples=1)
        clicks.append({"seconds": time.perf_counter() - start, "milliseconds": result.milliseconds,
                       "shape": list(result.composite.shape[:2])})
    print(CHILD_MARK + json.dumps(clicks), flush=True)


def run_bench(work_root=None, out="bench/results", progress=print) -> dict:
    from ..ml.deploy.onnx import export_onnx
    from .workspace import DEFAULT_WORK, TrainJob, Workspace, child_result

    started = time.monotonic()
    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    blend = work.scene("bunny")
    data = work.dataset(blend, DATASET, res=RESOLUTION, frames=FRAMES, no_beauty=True, reference_spp=0)
    run = work.run_dir(DATASET, RUN)
    work.train([TrainJob(data, run, "ssnrb", "s", steps=TRAIN_STEPS, lr=1e-3,
                        extra=("--base", "analytic", "--crop", "128"))])
    onnx_path = export_onnx(run)
    result = {"what": __doc__.split("\n\n")[1], "run": str(run), "factors": list(FACTORS)}
    progress("stages by resolution (fresh process, no torch)")
    stages = child_result(__name__, ["stages", onnx_path], STAGES_MARK, "the stages' process")
    if stages["torch_imported"]:
        raise RuntimeError("the stages' process imported torch: its numpy timings would not be Blender's")
    result["by_resolution"] = stages["rows"]
    result["accuracy"] = _accuracy(data, run, progress)
    progress(f"the preview at {SCENE_SIZE[0]}x{SCENE_SIZE[1]} (fresh process)")
    result["preview"] = child_result(__name__, [blend, run, *SCENE_SIZE], CHILD_MARK,
                                     f"the preview's Blender process at {SCENE_SIZE[0]}x{SCENE_SIZE[1]}")
    result["total_seconds"] = round(time.monotonic() - started, 1)
    result["machine"] = machine_facts(gl="Mesa llvmpipe (software)")
    write_results(out, "stage_speed", result, format_markdown(result))
    return result


def format_markdown(result: dict) -> str:
    lines = ["# The preview's compute per stage, by resolution and internal-resolution factor", "",
             "Written by `python -m ssnrb bench stages` (bench/stage_speed.py): two glass spheres "
             "(tests/synthetic_dataset.py), B size s on the analytic base in onnxruntime, numpy elsewhere; "
             "the prior as the preview traces it (every glass pixel, or on a grid of every k-th row and column at "
             "1280 px and more, analytic_prior.trace_every_for), B at 1/factor with its offset upsampled inside the "
             "glass; "
             f"{THREADS} threads, warm medians, in a process without torch (as Blender's); load average at the end "
             f"{result['machine']['load_average']}.", "",
             "| size | glass px | factor | prior | B | upsample | lookup | shading | total ms "
             "| prior, every pixel traced |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["by_resolution"]:
        every = r.get("trace_every", 1)
        prior = f"{r['prior']} (every {every})" if every > 1 else f"{r['prior']}"
        lines.append(f"| {r['width']}x{r['height']} | {r['glass_pixels']} | {r['factor']} | {prior} | {r['b']} | "
                     f"{r['upsample']} | {r['lookup']} | {r['shading']} | **{r['total']}** | "
                     f"{r.get('prior_every_pixel', r['prior'])} |")
    accuracy = result["accuracy"]
    lines += ["", f"## Accuracy by factor: bunny at {RESOLUTION} px, test frames {accuracy['frames']}", "",
              "Each factor's R-buffer upsampled to 256 px (joint bilateral, guided by the glass fronts) against "
              "the ray-traced targets; the change is against full-resolution B's R.L1.", "",
              "| what | factor | R.L1 | vs full-resolution B | albedo L1 |", "|---|---|---|---|---|"]
    for name, by_factor in accuracy["table"].items():
        for factor, cell in by_factor.items():
            lines.append(f"| {name} | {factor} | {cell['r_l1']:.4f} | {cell['r_l1_vs_full_resolution_b']:+.1%} | "
                         f"{cell['albedo_l1']:.4f} |")
    lines += ["", "The prior's row keeps its stand-ins where it fails (analytic_refraction's position); B's input "
              "and the offset row take the opaque point there (prior_channels). B's mean offset from the prior over "
              f"the glass pixels: {accuracy['b_offset_mean']:.2e} of the normalised box (side 2). The offset row is "
              "what the preview runs (the first table's costs)."]
    from ..ssnrb_addon.glass_shading import PROBE_STAGE

    clicks = result["preview"]
    second = clicks[-1]["milliseconds"]
    compute = {k: v for k, v in second.items() if k not in ("eevee", "load", PROBE_STAGE)}
    lines += ["", f"## The Preview button on the bunny scene at {SCENE_SIZE[0]}x{SCENE_SIZE[1]}", "",
              f"Fresh Blender process, no EEVEE comparison, 1 EEVEE sample; output {clicks[-1]['shape'][1]}x"
              f"{clicks[-1]['shape'][0]}. Seconds per click: "
              + ", ".join(f"{c['seconds']:.1f}" for c in clicks) + ".", "",
              "| stage (second click) | ms |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in second.items()]
    lines += ["| everything but the renders (EEVEE's, the scene probe's) and loading | "
              f"**{sum(compute.values()):.0f}** |", ""]
    return "\n".join(lines)


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out)
    print(format_markdown(result))
    return 0


if __name__ == "__main__":
    import sys

    if sys.argv[1] == "stages":
        _stages_child(sys.argv[2])
    else:
        _child(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
