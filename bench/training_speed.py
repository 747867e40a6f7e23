"""Training speed on this CPU: milliseconds per step (fp32, channels_last, bf16 autocast; B also on crops)
and the validation error each schedule, budget and crop reaches, so "faster" means faster at equal error.

    python -m ssnrb bench training [--work bench/work] [--out bench/results] [--seeds 3]
        -> training_speed.{json,md}

Per step: forward, loss, backward and an AdamW step, batch 4 of the bunny draft training
frames (64 px; B also on crops of 32 px around the glass as ``--crop 32`` draws them; R's trainer
does not crop), size s; B is ssnrb on the analytic base (its prior computed once beforehand, as
the trainer caches it), R the factored head on ground-truth R-buffers. Median of REPEATS steps
after WARMUP, 1 and 2 torch threads; bf16 autocast, emulated on a CPU without AMX or AVX-512
BF16, over BF16_REPEATS steps.

Convergence: real ``train`` / ``train-renderer`` runs (lr 2e-3, batch 4, size s, 1 thread
each, seeds 0..N-1) per setting: the cosine schedule (the default) or one-cycle
(``--schedule onecycle``), 500 or 250 steps, B on full frames or 32-px crops. B is ssnrb on
the *opaque* base (on the analytic base B stays at its prior whatever the schedule:
bench/results/analytic_base.md), R the factored head with direct light on that seed's
``bench base`` B (ssnrb, analytic base). The 500-step cosine runs are bench base's and bench
table1's (same names and settings, so reused). Each setting's time is steps x its measured
1-thread fp32 ms/step (the runs themselves share the CPU); a setting is as good as the
default when its final validation error is within 2 std (over the seeds) of the default's.
channels_last and bf16 change only the speed of the same fp32 arithmetic, so they are timed,
not re-trained.
"""

from __future__ import annotations


from .stats import cell, machine_facts, mean_std, median_ms, write_results

REPEATS, WARMUP, BF16_REPEATS = 9, 3, 1
PATHS = ("fp32", "channels_last", "bf16")
THREADS = (1, 2)
CROP = 32
LEARNING_RATE, BATCH_SIZE, SIZE, DEFAULT_SEEDS = 2e-3, 4, "s", 3
# setting name -> (schedule, steps, crop); "cosine_500" is the default (and bench base's / table1's runs)
B_SETTINGS = {"cosine_500": ("cosine", 500, None), "cosine_250": ("cosine", 250, None),
              "onecycle_500": ("onecycle", 500, None), "onecycle_250": ("onecycle", 250, None),
              "crop_cosine_500": ("cosine", 500, CROP), "crop_onecycle_500": ("onecycle", 500, CROP),
              "crop_onecycle_250": ("onecycle", 250, CROP)}
R_SETTINGS = {name: value for name, value in B_SETTINGS.items() if value[2] is None}
B_ERROR, R_ERRORS = "r_l1", ("l1", "t_l1")  # the val-split entries of the runs' log.jsonl


def run_bench(work_root=None, out="bench/results", seeds: int = DEFAULT_SEEDS, progress=print) -> dict:
    steps = step_times(work_root, progress)
    convergence = convergence_runs(work_root, seeds, progress)
    for network, settings in convergence.items():
        for name, row in settings.items():
            schedule, count, crop = (B_SETTINGS if network == "b" else R_SETTINGS)[name]
            ms = steps["ms_per_step"][f"crop_{crop or 'none'}"]["threads_1"]["fp32"][network]
            row["seconds"] = round(count * ms / 1000.0, 1)
    result = {**steps, "convergence": convergence, "seeds": seeds, "lr": LEARNING_RATE}
    write_results(out, "training_speed", result, format_markdown(result))
    return result


def _final_val(run_dir) -> dict:
    from ..formats.run_folder import read_log

    entries = [e for e in read_log(run_dir) if e.get("split") == "val"]
    return entries[-1] if entries else {}


def convergence_runs(work_root, seeds: int, progress=print) -> dict:
    """Train (or reuse) every setting's runs; per network and setting, the final val errors' mean ± std."""
    from . import pareto
    from .workspace import DEFAULT_WORK, RendererJob, TrainJob, Workspace

    work = Workspace(work_root or DEFAULT_WORK, workers=2, progress=progress)
    data = work.dataset(work.scene(pareto.SCENE), "bunny_draft", pareto.PRESET)
    folder = "bunny_draft"
    b_jobs, r_jobs, runs = [], [], {"b": {}, "r": {}}
    for seed in range(seeds):
        for name, (schedule, steps, crop) in B_SETTINGS.items():
            # the default's name is bench base's (analytic_base._run_name) so its runs are reused
            run = ("ssnrb_opaque_s" if name == "cosine_500" else f"speed_b_{name}") + f"_seed{seed}"
            extra = ("--base", "opaque", "--schedule", schedule, "--crop", str(crop or 0))  # 0: full frames
            b_jobs.append(TrainJob(data, work.run_dir(folder, run), "ssnrb", SIZE, steps=steps, seed=seed,
                                   batch_size=BATCH_SIZE, lr=LEARNING_RATE, extra=extra))
            runs["b"].setdefault(name, []).append(b_jobs[-1].out)
        generator = work.run_dir(folder, f"ssnrb_analytic_{SIZE}_seed{seed}")
        b_jobs.append(TrainJob(data, generator, "ssnrb", SIZE, steps=500, seed=seed, batch_size=BATCH_SIZE,
                               lr=LEARNING_RATE, extra=("--base", "analytic")))
        for name, (schedule, steps, _) in R_SETTINGS.items():
            run = ("table1_r_ssnrb" if name == "cosine_500" else f"speed_r_{name}") + f"_seed{seed}"
            r_jobs.append(RendererJob(data, work.run_dir(folder, run), steps=steps, generator=generator, size=SIZE,
                                      seed=seed, batch_size=BATCH_SIZE, lr=LEARNING_RATE,
                                      extra=("--head", "factored", "--schedule", schedule)))
            runs["r"].setdefault(name, []).append(r_jobs[-1].out)
    work.train(b_jobs)
    work.train(r_jobs)
    result = {}
    for network, settings in runs.items():
        errors = (B_ERROR,) if network == "b" else R_ERRORS
        for name, run_dirs in settings.items():
            finals = [_final_val(run) for run in run_dirs]
            result.setdefault(network, {})[name] = {error: mean_std([f.get(error) for f in finals])
                                                    for error in errors}
        for row in result[network].values():
            row["as_good_as_default"] = as_good_as(row, result[network]["cosine_500"], errors)
    return result


def as_good_as(row: dict, default: dict, errors) -> bool:
    """Whether every (lower-is-better) error of ``row`` is at most 2 std (the larger) above the default's."""
    return all(row[e]["mean"] - default[e]["mean"] <= 2 * max(row[e]["std"], default[e]["std"]) for e in errors)


def step_times(work_root=None, progress=print) -> dict:
    import torch

    from ..formats import contract
    from ..ml.data.crops import crop_batch
    from ..ml.data.refraction_frames import RefractionFrames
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
    return {"what": __doc__.split("\n\n")[2], "ms_per_step": results, "batch": 4, "size": "s", "crop": CROP,
            "repeats": REPEATS, "machine": machine_facts()}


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
    if "convergence" in result:
        lines += ["", f"## Final validation error per setting (mean ± std over {result['seeds']} seeds, "
                      f"lr {result['lr']}, 1 thread)", "",
                  "Time: steps x the 1-thread fp32 ms/step above. *as good*: within 2 std of the default "
                  "(cosine, 500 steps, full frames).", "",
                  "| network | setting | " + " | ".join(f"val {e}" for e in (B_ERROR,) + R_ERRORS)
                  + " | training s | as good as the default |", "|---|---|---|---|---|---|---|"]
        for network, settings in result["convergence"].items():
            for name, row in settings.items():
                values = [cell(row[e]) if e in row else "-" for e in (B_ERROR,) + R_ERRORS]
                lines.append(f"| {'B (ssnrb, opaque base)' if network == 'b' else 'R (factored, direct light)'} | "
                             f"{name.replace('_', ' ')} | " + " | ".join(values)
                             + f" | {row.get('seconds', '-')} | {'yes' if row['as_good_as_default'] else 'no'} |")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out, seeds=getattr(args, "seeds", None) or DEFAULT_SEEDS)
    print(format_markdown(result))
    return 0
