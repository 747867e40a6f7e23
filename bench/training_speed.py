"""Milliseconds per training step of B and R on this CPU: fp32, channels_last, bf16 autocast; B also on crops.

    python -m ssnrb bench training [--work bench/work] [--out bench/results]   -> training_speed.{json,md}

One step = forward, loss, backward and an AdamW step, batch 4 of the bunny draft training
frames (64 px; B also on crops of 32 px around the glass as ``--crop 32`` draws them; R's trainer
does not crop), size s; B is ssnrb
on the analytic base (its prior computed once beforehand, as the trainer caches it), R the
factored head on ground-truth R-buffers. Median of REPEATS steps after WARMUP, 1 and 2 torch
threads. bf16 autocast, emulated on a CPU without AMX or AVX-512 BF16, is timed over
BF16_REPEATS steps. The learning-rate schedule (linear warm-up, cosine decay: ml/train/loop.py)
is already one-cycle-like and is not varied here.
"""

from __future__ import annotations


from .stats import machine_facts, median_ms, write_results

REPEATS, WARMUP, BF16_REPEATS = 9, 3, 1
PATHS = ("fp32", "channels_last", "bf16")
THREADS = (1, 2)
CROP = 32


def run_bench(work_root=None, out="bench/results", progress=print) -> dict:
    import torch

    from ..formats import contract
    from ..ml.data.crops import crop_batch
    from ..ml.data.frames import RefractionFrames
    from ..ml.data.renderer_frames import RendererFrames
    from ..ml.models.build import build_generator
    from ..ml.models.generator import GeneratorConfig
    from ..ml.models.inference import generator_output, truth_rbuffer
    from ..ml.models.losses import generator_loss
    from ..ml.models.renderer import NeuralRenderer, RendererConfig, renderer_arguments, renderer_loss
    from ..ml.refraction.prior import FramesWithPrior
    from . import pareto
    from .workspace import DEFAULT_WORK, Workspace

    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    data = work.dataset(work.scene(pareto.SCENE), "bunny_draft", pareto.PRESET)
    manifest = contract.read_manifest(data)
    b_frames = FramesWithPrior(RefractionFrames(data, "train", manifest=manifest))
    r_frames = RendererFrames(data, "train", manifest=manifest)
    bounds = b_frames.bounds
    positions = [0, 1, 2, 3]
    b_batch = b_frames.batch(positions)
    r_batch = r_frames.batch(positions)
    r_batch["rbuffer"] = truth_rbuffer("ssnrb", r_batch, None, bounds)
    results = {}
    for crop in (None, CROP):
        bb = crop_batch(b_batch, crop, 0, 0) if crop else b_batch
        for threads in THREADS:
            torch.set_num_threads(threads)
            for path in PATHS:
                progress(f"crop {crop or 'none'}, {threads} thread(s), {path}")
                torch.manual_seed(0)
                generator = build_generator(GeneratorConfig.for_size("ssnrb", "s", bounds=manifest["bounds"],
                                                                     num_objects=len(manifest["opaque_objects"]),
                                                                     base="analytic"))
                renderer = NeuralRenderer(RendererConfig.for_size("ssnrb", "s", bounds=manifest["bounds"]))
                cells = {"r": None}
                networks = (
                        ("b", generator, lambda m, batch: generator_loss("ssnrb", generator_output(m, batch), batch,
                                                                         bounds, 0.01)[0]),
                        ("r", renderer, lambda m, batch: renderer_loss(m.display_image(**renderer_arguments(
                            m.config, batch, batch["rbuffer"])), batch["beauty"])[0]))
                for name, model, step_loss in networks[:1] if crop else networks:
                    batch = bb if name == "b" else r_batch
                    model.train()
                    if path == "channels_last":
                        model.to(memory_format=torch.channels_last)
                    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)

                    def step():
                        optimizer.zero_grad(set_to_none=True)
                        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=path == "bf16"):
                            loss = step_loss(model, batch)
                        loss.float().backward()
                        optimizer.step()

                    slow = path == "bf16"
                    cells[name] = round(median_ms(step, BF16_REPEATS if slow else REPEATS, 1 if slow else WARMUP), 2)
                results.setdefault(f"crop_{crop or 'none'}", {}).setdefault(f"threads_{threads}", {})[path] = cells
    machine = machine_facts()
    result = {"what": __doc__.split("\n\n")[1], "ms_per_step": results, "batch": 4, "size": "s", "crop": CROP,
              "repeats": REPEATS, "machine": machine}
    write_results(out, "training_speed", result, format_markdown(result))
    return result


def format_markdown(result: dict) -> str:
    machine = result["machine"]
    lines = ["# Milliseconds per training step (batch 4, size s)", "",
             f"Written by `python -m ssnrb bench training` (bench/training_speed.py); torch {machine['torch']}, "
             f"CPU capability {machine['cpu_capability']}, {machine['cpus']} cores, load average at the end "
             f"{machine['load_average']}. B: ssnrb on the analytic base; R: the factored head.", "",
             "| frames | threads | " + " | ".join(f"{p} B / R" for p in PATHS) + " |",
             "|---|---|" + "---|" * len(PATHS)]
    for crop, by_threads in result["ms_per_step"].items():
        for threads, cells in by_threads.items():
            lines.append(f"| {crop.replace('crop_', 'crop ')} | {threads.replace('threads_', '')} | "
                         + " | ".join(f"{cells[p]['b']:.1f} / " + (f"{cells[p]['r']:.1f}" if cells[p]["r"] else "-")
                                      for p in PATHS) + " |")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out)
    print(format_markdown(result))
    return 0
