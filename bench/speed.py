"""Milliseconds per frame of every stage, per method, resolution and numeric path.

    python -m ssnrb bench speed [--work bench/work] [--out bench/results]   -> speed.{json,md,png}

Stages at batch 1, warm, median of 7 (2 for a path slower than 0.5 s, bench/stats.py; one
slower than SKIP_AFTER_MS is not run at the larger sizes) in this process (torch.inference_mode): ``prior``
(the analytic prior's channels, for B on the analytic base), ``b`` (B's forward), ``lookup``
(W2S projection + texture lookup), ``r`` (R's forward), for each B of the rows below and the
factored R, at 64, 128 and 256 px, on 1 and 2 torch threads, through the paths of PATHS:
fp32, bf16 autocast, channels_last, both, and onnxruntime (ml/deploy/onnx.py; its threads set
to match). Each path's max abs difference from fp32 is stated: of B's raw output (normalised
world position, NDC or UV) and of R's display image. The G-buffer render, where measured, is
EEVEE's from ``bench pareto``'s baselines (64 px, software GL here).

Inputs: the first test frame of the bunny draft dataset (bench/work, made if missing), at 128
and 256 px its buffers repeated per pixel (nearest), so the scene and its glass share are the
same at every size; speed does not depend on the weights, but the differences do, so the
networks are trained ones from bench/work where they exist (else trained here, 500 steps).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from .stats import REPEATS, machine_facts, median_ms, write_results

RESOLUTIONS = (64, 128, 256)
THREADS = (1, 2)
PATHS = ("fp32", "bf16", "channels_last", "channels_last_bf16", "onnxruntime")
# a path slower than this at one resolution is not run at the larger ones (its cell says so)
SKIP_AFTER_MS = 500.0
DATASET = "bunny_draft"
# row -> (method, size, base or None, run name in bench/work/runs/bunny_draft)
ROWS = {"ssnrb-analytic/s": ("ssnrb", "s", "analytic", "ssnrb_analytic_s_seed0"),
        "ssnrb-opaque/s": ("ssnrb", "s", "opaque", "ssnrb_opaque_s_seed0"),
        "ssnrb-opaque/xs": ("ssnrb", "xs", "opaque", "ssnrb_opaque_xs_seed0"),
        "screen-analytic/s": ("screen", "s", "analytic", "screen_analytic_s_seed0"),
        "uv/s": ("uv", "s", None, "uv_s_seed0")}
RENDERER_RUN = "r_truth_factored_s_seed0"
STEPS, BATCH_SIZE, LEARNING_RATE = 500, 4, 2e-3


def _upsampled(batch: dict, factor: int) -> dict:
    """The frame's buffers at ``factor`` x the resolution, each pixel repeated (the scene unchanged)."""
    if factor == 1:
        return batch
    out = dict(batch)
    for key in ("opaque", "glass_mask", "screen"):
        out[key] = batch[key].repeat_interleave(factor, -1).repeat_interleave(factor, -2)
    out["glass"] = batch["glass"].repeat_interleave(factor, -1).repeat_interleave(factor, -2)
    out.pop("prior", None)
    return out


class _Path:
    """Runs a torch module one way: fp32, bf16 autocast, channels_last, both, or its ONNX export."""

    def __init__(self, name: str, module, onnx_file: Path | None, input_names: list[str], threads: int):
        import torch

        self.name, self.input_names = name, input_names
        self.channels_last = name.startswith("channels_last")
        self.bf16 = name.endswith("bf16")
        self.module = module
        if self.channels_last:
            module.to(memory_format=torch.channels_last)
        else:
            module.to(memory_format=torch.contiguous_format)
        self.session = None
        if name == "onnxruntime":
            import onnxruntime

            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
            self.session = onnxruntime.InferenceSession(str(onnx_file), options, providers=["CPUExecutionProvider"])

    def prepare(self, inputs: list):
        import torch

        if self.session is not None:
            return {n: t.float().numpy() for n, t in zip(self.input_names, inputs)}
        if self.channels_last:
            return [t.contiguous(memory_format=torch.channels_last) if t.ndim == 4 else t for t in inputs]
        return inputs

    def __call__(self, prepared):
        import torch

        if self.session is not None:
            return torch.from_numpy(self.session.run(None, prepared)[0])
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            return self.module(**dict(zip(self.input_names, prepared))).float()


def _runs(work) -> tuple[dict, Path, Path]:
    """Trained B runs of ROWS, the factored R (trained here where bench/work lacks them), the dataset."""
    from . import pareto
    from .workspace import RendererJob, TrainJob

    blend = work.scene(pareto.SCENE)
    data = work.dataset(blend, DATASET, pareto.PRESET)
    jobs = {}
    for row, (method, size, base, run) in ROWS.items():
        jobs[row] = TrainJob(data, work.run_dir(DATASET, run), method, size, steps=STEPS, seed=0,
                             batch_size=BATCH_SIZE, lr=LEARNING_RATE, extra=("--base", base) if base else ())
    renderer = RendererJob(data, work.run_dir(DATASET, RENDERER_RUN), steps=STEPS,
                           generator=jobs["ssnrb-analytic/s"].out, rbuffer_source="truth", size="s",
                           batch_size=BATCH_SIZE, lr=LEARNING_RATE,
                           extra=("--head", "factored"))
    work.train(list(jobs.values()))
    work.train([renderer])
    return {row: job.out for row, job in jobs.items()}, renderer.out, data


def run_bench(work_root=None, out="bench/results", progress=print) -> dict:
    import torch

    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.deploy.onnx import export_onnx
    from ..ml.image.display import display
    from ..ml.models.checkpoint import load_generator, load_renderer
    from ..ml.models.inference import generator_arguments, model_bounds, rbuffer_from_output
    from ..ml.models.renderer import renderer_arguments
    from ..ml.refraction.prior import prior_channels
    from .workspace import DEFAULT_WORK, Workspace

    started = time.monotonic()
    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    runs, renderer_run, data = _runs(work)
    frames = RefractionFrames(data, "test")
    textures = frames.object_textures()
    base_batch = frames.batch([0])
    renderer = load_renderer(renderer_run).eval()
    generators = {row: load_generator(run).eval() for row, run in runs.items()}
    result = {"rows": {}, "renderer": {"run": str(renderer_run), "head": renderer.config.head}}
    too_slow: dict = {}  # (network, path) -> why it is skipped at larger resolutions
    with tempfile.TemporaryDirectory() as tmp:
        onnx_files = {row: export_onnx(run, Path(tmp) / f"{row.replace('/', '_')}.onnx") for row, run in runs.items()}
        onnx_files["R"] = export_onnx(renderer_run, Path(tmp) / "renderer.onnx")
        for resolution in RESOLUTIONS:
            batch = _upsampled(base_batch, resolution // 64)
            with torch.inference_mode():
                prior = prior_channels(batch, frames.bounds)
            for threads in THREADS:
                torch.set_num_threads(threads)
                progress(f"{resolution} px, {threads} thread(s)")
                with torch.inference_mode():
                    prior_ms = median_ms(lambda: prior_channels(batch, frames.bounds))
                for row, model in generators.items():
                    method = model.config.method
                    bounds = model_bounds(model) or frames.bounds
                    if model.config.base == "analytic":
                        inputs = [batch["opaque"], batch["glass"], prior]
                    else:
                        inputs = list(generator_arguments(model, batch))
                    names = ["opaque", "glass"] + (["prior"] if len(inputs) == 3 else [])
                    cells, reference = {}, None
                    for path_name in PATHS:
                        if (row, path_name, threads) in too_slow:
                            cells[path_name] = {"skipped": too_slow[row, path_name, threads]}
                            continue
                        path = _Path(path_name, model, onnx_files[row], names, threads)
                        prepared = path.prepare(inputs)
                        output = path(prepared)
                        reference = output if path_name == "fp32" else reference
                        with torch.inference_mode():
                            lookup_ms = median_ms(lambda: rbuffer_from_output(method, output, batch, bounds, textures))
                        cells[path_name] = {"b": round(median_ms(lambda: path(prepared)), 3),
                                            "lookup": round(lookup_ms, 3),
                                            "max_abs_difference": float((output - reference).abs().max())}
                        if cells[path_name]["b"] > SKIP_AFTER_MS:
                            too_slow[row, path_name, threads] = f"{cells[path_name]['b']:.0f} ms at {resolution} px"
                    model.to(memory_format=torch.contiguous_format)
                    entry = result["rows"].setdefault(row, {"method": method, "size": model.config.size,
                                                            "base": model.config.base, "ms": {}})
                    entry["ms"].setdefault(str(resolution), {})[f"threads_{threads}"] = {
                        "prior": round(prior_ms, 3) if model.config.base == "analytic" else None, "paths": cells}
                # R, fed the ssnrb-analytic R-buffer of this frame
                with torch.inference_mode():
                    rbuffer = rbuffer_from_output("ssnrb", generators["ssnrb-analytic/s"](
                        batch["opaque"], batch["glass"], prior).float(), batch,
                        model_bounds(generators["ssnrb-analytic/s"]), textures)["rbuffer_texture"]
                arguments = renderer_arguments(renderer.config, batch, rbuffer)
                names, inputs = list(arguments), list(arguments.values())
                cells, reference = {}, None
                for path_name in PATHS:
                    if ("R", path_name, threads) in too_slow:
                        cells[path_name] = {"skipped": too_slow["R", path_name, threads]}
                        continue
                    path = _Path(path_name, renderer, onnx_files["R"], names, threads)
                    prepared = path.prepare(inputs)
                    image = display(path(prepared))
                    reference = image if path_name == "fp32" else reference
                    cells[path_name] = {"r": round(median_ms(lambda: path(prepared)), 3),
                                        "max_abs_difference": float((image - reference).abs().max())}
                    if cells[path_name]["r"] > SKIP_AFTER_MS:
                        too_slow["R", path_name, threads] = f"{cells[path_name]['r']:.0f} ms at {resolution} px"
                renderer.to(memory_format=torch.contiguous_format)
                result["renderer"].setdefault("ms", {}).setdefault(str(resolution), {})[f"threads_{threads}"] = cells
    baselines = work.root / "baselines" / DATASET / "render_baselines.json"
    if baselines.is_file():
        import json

        measured = json.loads(baselines.read_text(encoding="utf-8"))
        result["gbuffer_ms_per_frame"] = {"64": measured.get("gbuffer_ms_per_frame"), "engine": "EEVEE, software GL"}
    result.update(paths=list(PATHS), resolutions=list(RESOLUTIONS), threads=list(THREADS), repeats=REPEATS,
                  what=__doc__.split("\n\n")[1], total_seconds=round(time.monotonic() - started, 1),
                  machine=machine_facts())
    result["fastest"] = fastest_paths(result)
    write_results(out, "speed", result, format_markdown(result))
    draw(result, out / "speed.png")
    return result


# a path "keeps accuracy" when its output stays this close to fp32: B's normalised positions (a
# 64-px pixel is ~1/32 of the box) and R's display values (1/255 is one 8-bit step)
KEEPS_ACCURACY = {"b": 1e-3, "r": 1.0 / 255}


def fastest_paths(result: dict) -> dict:
    """Per network and resolution (2 threads): the fastest path whose difference from fp32 stays in KEEPS_ACCURACY."""
    fastest = {}
    for row, entry in result["rows"].items():
        for resolution, cells in entry["ms"].items():
            paths = cells["threads_2"]["paths"]
            kept = {p: c["b"] for p, c in paths.items() if "b" in c and c["max_abs_difference"] <= KEEPS_ACCURACY["b"]}
            fastest.setdefault(row, {})[resolution] = min(kept, key=kept.get)
    for resolution, cells in result["renderer"]["ms"].items():
        paths = cells["threads_2"]
        kept = {p: c["r"] for p, c in paths.items() if "r" in c and c["max_abs_difference"] <= KEEPS_ACCURACY["r"]}
        fastest.setdefault("R", {})[resolution] = min(kept, key=kept.get)
    return fastest


def format_markdown(result: dict) -> str:
    lines = ["# Milliseconds per frame, per stage, resolution and path", "",
             "Written by `python -m ssnrb bench speed` (bench/speed.py): batch 1, warm, "
             f"median of {result['repeats']}; "
             f"torch {result['machine']['torch']}, {result['machine']['cpus']} cores, load average at the end "
             f"{result['machine']['load_average']}. `prior` is the analytic prior's channels (fp32 torch); "
             "diff = max abs difference from fp32 (B: normalised position / NDC / UV; R: display image).", ""]
    for threads in result["threads"]:
        lines += [f"## {threads} thread(s): B + lookup (prior where the base is analytic)", "",
                  "| row | px | prior | " + " | ".join(f"{p} b / lookup (diff)" for p in result["paths"]) + " |",
                  "|---|---|---|" + "---|" * len(result["paths"])]
        for row, entry in result["rows"].items():
            for resolution, cells in entry["ms"].items():
                cell = cells[f"threads_{threads}"]
                prior = f"{cell['prior']:.1f}" if cell["prior"] is not None else "-"
                lines.append(f"| {row} | {resolution} | {prior} | " + " | ".join(
                    f"{c['b']:.1f} / {c['lookup']:.1f} ({c['max_abs_difference']:.1e})" if "b" in c
                    else f"not run ({c['skipped']})" for c in cell["paths"].values()) + " |")
        lines += ["", f"## {threads} thread(s): R ({result['renderer']['head']} head, size s)", "",
                  "| px | " + " | ".join(f"{p} (diff)" for p in result["paths"]) + " |",
                  "|---|" + "---|" * len(result["paths"])]
        for resolution, cells in result["renderer"]["ms"].items():
            lines.append(f"| {resolution} | " + " | ".join(
                f"{c['r']:.1f} ({c['max_abs_difference']:.1e})" if "r" in c else f"not run ({c['skipped']})"
                for c in cells[f"threads_{threads}"].values()) + " |")
        lines.append("")
    lines += ["## Fastest path that keeps accuracy (2 threads)", "",
              f"B within {KEEPS_ACCURACY['b']} of fp32, R within 1/255: "
              + "; ".join(f"{name}: " + ", ".join(f"{r} px {p}" for r, p in by.items())
                          for name, by in result["fastest"].items()), ""]
    if result.get("gbuffer_ms_per_frame"):
        lines.append(f"G-buffer render (EEVEE, software GL, 64 px, from bench pareto's baselines): "
                     f"{result['gbuffer_ms_per_frame']['64']:.0f} ms")
    return "\n".join(lines) + "\n"


def draw(result: dict, path: Path) -> None:
    """ms (2 threads, the fastest accurate path) against resolution, one line per row and R, stacked by stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4.5))
    resolutions = result["resolutions"]
    for row, entry in result["rows"].items():
        totals = []
        for resolution in resolutions:
            cell = entry["ms"][str(resolution)]["threads_2"]
            best = cell["paths"][result["fastest"][row][str(resolution)]]
            totals.append((cell["prior"] or 0.0) + best["b"] + best["lookup"])
        axis.plot(resolutions, totals, marker="o", label=f"{row} (prior + B + lookup)")
    totals = [result["renderer"]["ms"][str(r)]["threads_2"][result["fastest"]["R"][str(r)]]["r"] for r in resolutions]
    axis.plot(resolutions, totals, marker="s", linestyle="--", color="black", label="R (factored, s)")
    axis.axhline(30, color="grey", linewidth=0.8)
    axis.text(resolutions[0], 31, "30 ms", color="grey")
    axis.set_xscale("log", base=2)
    axis.set_yscale("log")
    axis.set_xticks(resolutions, [f"{r}²" for r in resolutions])
    axis.set_xlabel("resolution (px)")
    axis.set_ylabel("ms per frame (2 threads, fastest accurate path)")
    axis.legend(fontsize=7)
    axis.grid(True, which="both", alpha=0.3)
    figure.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    figure.savefig(tmp, dpi=120)
    plt.close(figure)
    os.replace(tmp, path)


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out)
    print(format_markdown(result))
    return 0
