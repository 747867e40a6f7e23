"""What B's training data costs against the number of glass objects: per-object layers, or the file's depth peels.

    ./run ssnrb bench train-objects [--counts 1 10 50] [--frames 40] [--res 64]
        -> bench/results/train_objects.{json,md}

The scene is failure_cases.spheres_scene (as bench export-objects): ``count`` glass spheres covering about as much
of the frame however many they are, exported at the draft's settings without beauty or test references. Its train
split is then read both ways RefractionFrames can (ml/data/refraction_frames.py): ``objects``, a layer per glass
object (what training read before, and still reads for a B that runs once per object), and ``stored``, the file's
depth peels as they are (what a B that packs its glass reads now). For each: the seconds to decode the split into
its array cache, the cache's bytes on disk (the glass array's and the glass triangles' apart), the analytic prior
over the split's frames (FramesWithPrior, once per frame), and the Bake's training step of a B of size s on the
analytic base that packs its glass (GeneratorTask.loss plus backward and AdamW, the Bake's batch and crop), a
median of interleaved steps. The two ways' losses must agree: their largest difference is in the JSON.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from .export_speed import export_timings
from .stats import folder_bytes, write_results

WAYS = ("objects", "stored")
TIMED_STEPS = 12  # per way, after one warm-up step each


def _frames(dataset: Path, glass_as: str) -> tuple:
    """(RefractionFrames of the train split with its cache written, seconds to write it, its cache folder)."""
    from ..ml.data.refraction_frames import CACHE_DIR_NAME, RefractionFrames

    started = time.perf_counter()
    frames = RefractionFrames(dataset, "train", cache=True, glass_as=glass_as)
    seconds = time.perf_counter() - started
    folder = dataset / CACHE_DIR_NAME / ("train-peels" if frames.peels else "train")
    return frames, seconds, folder


def _training_steps(dataset: Path, steps: int) -> dict:
    """Per way: median seconds of a training step, and its losses (interleaved, the same model and batches)."""
    import copy

    import torch

    from ..ml.models.build import build_generator
    from ..ml.models.generator import GeneratorConfig
    from ..ml.refraction.prior import FramesWithPrior
    from ..ml.train import distributed
    from ..ml.train.train_generator import GeneratorSettings, GeneratorTask, default_crop

    frames = {way: FramesWithPrior(_frames(dataset, way)[0]) for way in WAYS}
    first = frames["objects"]
    for wrapped in frames.values():  # a first call warms numpy's and the prior's caches, for both ways alike
        FramesWithPrior(wrapped.frames).batch([0])
    prior_seconds = {}
    for way, wrapped in frames.items():  # the prior of every train frame, once (FramesWithPrior keeps it)
        started = time.perf_counter()
        wrapped.batch(range(len(wrapped)))
        prior_seconds[way] = (time.perf_counter() - started) / len(wrapped)
    torch.manual_seed(0)
    config = GeneratorConfig.for_size("ssnrb", "s", num_objects=first.num_objects, bounds=first.manifest["bounds"],
                                      base="analytic", glass_slots=True)
    settings = GeneratorSettings(crop=default_crop(first.manifest["settings"]["resolution"]))
    launch, device = distributed.launch_from_environment(), torch.device("cpu")
    model = build_generator(config).train()
    models = {way: copy.deepcopy(model) for way in WAYS}
    optimizers = {way: torch.optim.AdamW(models[way].parameters(), lr=1e-3) for way in WAYS}
    seconds, losses = {way: [] for way in WAYS}, {way: [] for way in WAYS}
    for step in range(steps + 1):
        for way in (WAYS if step % 2 == 0 else WAYS[::-1]):
            task = GeneratorTask(models[way], models[way], "ssnrb", settings, frames[way], None, launch, device)
            started = time.perf_counter()
            loss, _ = task.loss(step)
            optimizers[way].zero_grad(set_to_none=True)
            loss.backward()
            optimizers[way].step()
            if step:  # the first step of each warms up
                seconds[way].append(time.perf_counter() - started)
            losses[way].append(float(loss))
    return {"step_seconds": {way: float(np.median(seconds[way])) for way in WAYS},
            "prior_seconds_per_frame": prior_seconds, "batch_size": settings.batch_size, "crop": settings.crop,
            "largest_loss_difference": max(abs(a - b) for a, b in zip(losses["objects"], losses["stored"]))}


def format_markdown(result: dict) -> str:
    lines = ["# B's training data against glass objects: per-object layers or the file's depth peels", "",
             f"`./run ssnrb bench train-objects` on failure_cases.spheres_scene, {result['frames']} frames at "
             f"{result['resolution']}² (train split: {result['train_frames']} frames), draft settings; load average "
             f"before {result['load_average_before'][0]:.2f}. objects: a glass layer per object, as training read "
             "every dataset before; stored: the file's depth peels, as a B that packs its glass reads them now. Step: "
             "the Bake's training step of a B of size s on the analytic base that packs its glass "
             f"(batch {result['batch_size']}, crop {result['crop']}), median of {TIMED_STEPS} interleaved steps.", "",
             "| glass objects | peels | way | cache written | cache on disk | of it: glass | glass triangles "
             "| prior per frame | training step | largest loss difference |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for count, row in result["counts"].items():
        for way in WAYS:
            part = row[way]
            lines.append(f"| {count} | {row['peels']} | {way} | {part['cache_seconds']:.1f} s | "
                         f"{part['cache_bytes'] / 2 ** 20:.1f} MiB | {part['glass_bytes'] / 2 ** 20:.1f} MiB | "
                         f"{part['glass_mesh_bytes'] / 2 ** 20:.1f} MiB | {1000 * part['prior_seconds_per_frame']:.0f} ms "
                         f"| {1000 * part['step_seconds']:.0f} ms | {row['largest_loss_difference']:.1e} |")
    return "\n".join(lines) + "\n"


def run(args=None) -> int:
    from .. import ensure_registered
    from ..ssnrb_addon.scenes.failure_cases import spheres_scene

    counts, frames, resolution = args.counts or [1, 10, 50], args.frames or 40, args.res or 64
    ensure_registered()
    result = {"resolution": resolution, "frames": frames, "load_average_before": list(os.getloadavg()), "counts": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for count in counts:
            dataset = Path(tmp) / f"spheres{count}"
            export_timings(spheres_scene(Path(tmp) / f"spheres{count}.blend", count), dataset, resolution, frames, None,
                           reference_spp=0)
            row = {}
            for way in WAYS:
                loaded, seconds, folder = _frames(dataset, way)
                row[way] = {"cache_seconds": seconds, "cache_bytes": folder_bytes(folder),
                            "glass_bytes": (folder / "glass.npy").stat().st_size,
                            "glass_mesh_bytes": (folder / "glass_mesh.npy").stat().st_size}
                row["peels"] = loaded.peel_count or row.get("peels")
                result["train_frames"] = len(loaded)
            steps = _training_steps(dataset, TIMED_STEPS)
            for way in WAYS:
                row[way]["step_seconds"] = steps["step_seconds"][way]
                row[way]["prior_seconds_per_frame"] = steps["prior_seconds_per_frame"][way]
            row["largest_loss_difference"] = steps["largest_loss_difference"]
            result.update(batch_size=steps["batch_size"], crop=steps["crop"])
            result["counts"][str(count)] = row
            print(f"{count} glass objects: " + ", ".join(
                f"{way} cache {row[way]['cache_bytes'] / 2 ** 20:.1f} MiB, step {1000 * row[way]['step_seconds']:.0f} ms"
                for way in WAYS), flush=True)
            shutil.rmtree(dataset, ignore_errors=True)
    result["load_average_after"] = list(os.getloadavg())
    write_results(Path(args.out), "train_objects", result, format_markdown(result))
    print(format_markdown(result))
    return 0
