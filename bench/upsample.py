"""B at a lower internal resolution, upsampled with the full-resolution G-buffers as guide: accuracy and ms per factor.

    python -m ssnrb bench upsample [--work bench/work] [--out bench/results]   -> upsample.{json,md}

For factors 1, 2 and 4 (ml/refraction/upsample.py: B, and the analytic prior where B takes one,
on every factor-th pixel; a joint bilateral upsampling of the output; the W2S projection and
lookup at full resolution): R.L1 and L1 against the ray-traced refracted albedo on the bunny
draft test split (64 px, so factor 4 runs B at 16 px), each against the same full-resolution
reference, for the analytic prior alone and the B rows of bench/speed.py (the same trained runs).
Milliseconds at 256 px output (the first test frame with each pixel repeated, as bench speed
does; fp32 torch, 1 and 2 threads, median of 7 warm runs): prior, B, upsampling, lookup.
R (the factored head, ml/models/renderer.renderer_display_at: its shading at 1/factor, the
textures it multiplies at full resolution), fed the full-resolution ssnrb-analytic R-buffer:
L1, T.L1 and FLIP against ``bench pareto``'s 1024-spp references of its test frames, and ms at 256 px.
"""

from __future__ import annotations

import time

from .stats import machine_facts, write_results

FACTORS = (1, 2, 4)
TIMING_RESOLUTION = 256
THREADS = (1, 2)


def _rbuffer(name: str, model, batch: dict, bounds, textures, factor: int) -> dict:
    """The R-buffer result at full resolution of a B (or of the analytic prior) run at 1/factor."""
    from ..ml.models.inference import generator_output_at, model_bounds, rbuffer_from_output
    from ..ml.refraction.analytic import analytic_refraction
    from ..ml.refraction.upsample import glass_guide, guided_upsample, point_sampled

    if model is None:  # the analytic prior: its world position upsampled like B's
        low = point_sampled(batch, factor)
        position = analytic_refraction(low, bounds)["position"]
        normalised = guided_upsample(bounds.normalise(position), glass_guide(batch["glass"]), factor)
        return rbuffer_from_output("ssnrb", normalised, batch, bounds, textures)
    output = generator_output_at(model, batch, factor)
    return rbuffer_from_output(model.config.method, output.float(), batch, model_bounds(model) or bounds, textures)


def _stage_ms(name: str, model, batch: dict, bounds, textures, factor: int) -> dict:
    from ..ml.models.inference import generator_output, model_bounds, rbuffer_from_output
    from ..ml.refraction.analytic import analytic_refraction
    from ..ml.refraction.prior import prior_channels
    from ..ml.refraction.upsample import glass_guide, guided_upsample, point_sampled
    from .stats import median_ms

    low = point_sampled({k: v for k, v in batch.items() if k != "prior"}, factor)
    stages = {}
    if model is None:
        stages["prior"] = median_ms(lambda: analytic_refraction(low, bounds))
        output = bounds.normalise(analytic_refraction(low, bounds)["position"])
        method, box = "ssnrb", bounds
    else:
        method, box = model.config.method, model_bounds(model) or bounds
        if model.config.base == "analytic":
            stages["prior"] = median_ms(lambda: prior_channels(low, bounds))
            low["prior"] = prior_channels(low, bounds)
        stages["b"] = median_ms(lambda: generator_output(model, low))
        output = generator_output(model, low).float()
    # the guide is the full-resolution glass buffer rearranged: part of the upsampling's cost
    stages["upsample"] = (median_ms(lambda: guided_upsample(output, glass_guide(batch["glass"]), factor))
                          if factor > 1 else 0.0)
    full = guided_upsample(output, glass_guide(batch["glass"]), factor)
    stages["lookup"] = median_ms(lambda: rbuffer_from_output(method, full, batch, box, textures))
    stages = {k: round(v, 3) for k, v in stages.items()}
    stages["total"] = round(sum(stages.values()), 3)
    return stages


def _renderer_rows(work, data, frames, generator, renderer_run, bounds, textures) -> dict:
    """R's image per factor against the 1024-spp references, and its ms at 256 px (1 and 2 threads)."""
    import numpy as np
    import torch

    from ..ml.eval.image_metrics import frame_metrics
    from ..ml.image.display import display_inverse
    from ..ml.models.checkpoint import load_renderer
    from ..ml.models.inference import generator_output, model_bounds, rbuffer_from_output
    from ..ml.models.renderer import renderer_display_at
    from . import pareto
    from .speed import _upsampled
    from .stats import median_ms

    renderer = load_renderer(renderer_run).eval()
    blend = work.scene(pareto.SCENE)
    baselines, folder = pareto._baselines(work, blend, data, pareto.DEFAULT_FRAMES, pareto.EEVEE_TAA_SAMPLES)
    references = pareto._load_references(folder, baselines)
    positions = [frames.frame_indices.index(i) for i in baselines["frames"]]

    def rbuffer_of(batch):
        output = generator_output(generator, batch).float()
        return rbuffer_from_output("ssnrb", output, batch, model_bounds(generator), textures)["rbuffer_texture"]

    rows = {}
    with torch.inference_mode():
        batch = frames.batch(positions)
        rbuffer = rbuffer_of(batch)
        for factor in FACTORS:
            images = display_inverse(renderer_display_at(renderer, batch, rbuffer, factor)).double()
            values: dict = {}
            for i, index in enumerate(baselines["frames"]):
                target = torch.from_numpy(np.ascontiguousarray(references[index].transpose(2, 0, 1))).double()
                for key, value in frame_metrics(target, images[i], batch["glass_mask"][i]).items():
                    if value is not None:
                        values.setdefault(key, []).append(value)
            rows[str(factor)] = {k: float(np.mean(values[k])) for k in ("l1", "t_l1", "flip", "ssim")}
        timing = _upsampled(frames.batch([0]), TIMING_RESOLUTION // 64)
        timing_rbuffer = rbuffer_of(timing)
        for threads in THREADS:
            torch.set_num_threads(threads)
            for factor in FACTORS:
                rows[str(factor)].setdefault("ms_256", {})[f"threads_{threads}"] = round(
                    median_ms(lambda: renderer_display_at(renderer, timing, timing_rbuffer, factor)), 3)
    return {"run": str(renderer_run), "frames": baselines["frames"], "reference_spp": baselines.get("reference_spp"),
            "by_factor": rows}


def run_bench(work_root=None, out="bench/results", progress=print) -> dict:
    import torch

    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.eval.rbuffer_metrics import MaskedMean, rbuffer_metrics
    from ..ml.models.checkpoint import load_generator
    from .speed import ROWS, _runs, _upsampled
    from .workspace import DEFAULT_WORK, Workspace

    started = time.monotonic()
    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    runs, renderer_run, data = _runs(work)
    frames = RefractionFrames(data, "test")
    bounds, textures = frames.bounds, frames.object_textures()
    models = {"analytic": None, **{row: load_generator(run).eval() for row, run in runs.items()}}
    table = {}
    torch.set_num_threads(2)
    with torch.inference_mode():
        for name, model in models.items():
            progress(f"accuracy {name}")
            for factor in FACTORS:
                accumulators: dict[str, MaskedMean] = {}
                for start in range(0, len(frames), 4):
                    batch = frames.batch(range(start, min(start + 4, len(frames))))
                    result = _rbuffer(name, model, batch, bounds, textures, factor)
                    method = "ssnrb" if model is None else model.config.method
                    rbuffer_metrics(method, result, batch, accumulators, textures, bounds)
                table.setdefault(name, {})[str(factor)] = {"r_l1": accumulators["r_l1"].value(),
                                                           "albedo_l1": accumulators["albedo_l1"].value()}
        timing_batch = _upsampled(frames.batch([0]), TIMING_RESOLUTION // 64)
        for threads in THREADS:
            torch.set_num_threads(threads)
            for name, model in models.items():
                progress(f"ms {name}, {threads} thread(s)")
                for factor in FACTORS:
                    table[name][str(factor)].setdefault("ms_256", {})[f"threads_{threads}"] = _stage_ms(
                        name, model, timing_batch, bounds, textures, factor)
    progress("R at lower internal resolutions")
    renderer_table = _renderer_rows(work, data, frames, models["ssnrb-analytic/s"], renderer_run, bounds, textures)
    for name, by_factor in table.items():
        full = by_factor["1"]["r_l1"]
        for cell in by_factor.values():
            cell["r_l1_vs_factor_1"] = cell["r_l1"] / full - 1.0 if full else None
    result = {"what": __doc__.split("\n\n")[1], "factors": list(FACTORS),
              "rows": {k: list(v) for k, v in ROWS.items()}, "table": table, "renderer": renderer_table,
              "frames": len(frames), "resolution": int(frames.batch([0])["opaque"].shape[-1]),
              "total_seconds": round(time.monotonic() - started, 1),
              "machine": machine_facts()}
    write_results(out, "upsample", result, format_markdown(result))
    return result


def format_markdown(result: dict) -> str:
    lines = ["# B at a lower internal resolution, guided upsampling", "",
             f"Written by `python -m ssnrb bench upsample` (bench/upsample.py). Accuracy: bunny draft test split "
             f"({result['frames']} frames at {result['resolution']} px), each factor against the same full-resolution "
             "reference. ms: 256 px output, fp32 torch, median of 7 warm runs (prior + B at 256/factor px, "
             f"upsampling and lookup at 256 px). Load average at the end {result['machine']['load_average']}.", "",
             "| row | factor | R.L1 | vs factor 1 | albedo L1 | ms 1 thread (prior / B / upsample / lookup) "
             "| ms 2 threads |",
             "|---|---|---|---|---|---|---|"]

    def ms(stages):
        parts = [f"{stages.get(k, 0.0):.1f}" for k in ("prior", "b", "upsample", "lookup")]
        return f"**{stages['total']:.1f}** ({' / '.join(parts)})"

    for name, by_factor in result["table"].items():
        for factor, cell in by_factor.items():
            change = cell["r_l1_vs_factor_1"]
            lines.append(f"| {name} | {factor} | {cell['r_l1']:.4f} | {change:+.1%} | {cell['albedo_l1']:.4f} | "
                         f"{ms(cell['ms_256']['threads_1'])} | {ms(cell['ms_256']['threads_2'])} |")
    renderer = result.get("renderer")
    if renderer:
        lines += ["", f"## R (factored head, shading at 1/factor), fed the ssnrb-analytic R-buffer; "
                      f"{renderer['reference_spp']}-spp references of frames {renderer['frames']}", "",
                  "| factor | L1 | T.L1 | FLIP | SSIM | ms at 256 px, 1 thread | 2 threads |",
                  "|---|---|---|---|---|---|---|"]
        for factor, row in renderer["by_factor"].items():
            lines.append(f"| {factor} | {row['l1']:.4f} | {row['t_l1']:.4f} | {row['flip']:.4f} | {row['ssim']:.4f} | "
                         f"{row['ms_256']['threads_1']:.1f} | {row['ms_256']['threads_2']:.1f} |")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out)
    print(format_markdown(result))
    return 0
