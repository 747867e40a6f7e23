"""Milliseconds of the analytic prior per frame, at the sizes artists render; it and B with many glass objects.

    python -m ssnrb bench prior [--out bench/results]   -> bench/results/prior_speed.{json,md}

The prior is image_space/analytic_prior.py, the one implementation that training (through
ml/refraction/analytic.py) and the Blender preview run: numpy, its glass pixels traced in slices on
as many threads as the CPU has cores (recorded). The frames are
tests/synthetic_dataset.py's exact scenes (glass spheres over a textured ground), made in
seconds at any size, each row's glass pixels counted:

- by resolution: the two-sphere frame at 64², 128², 256², 512², 1024² and 1920x1080;
- by object count: 1, 10 and 50 spheres at 256² on a grid, radii shrinking as 1/sqrt(count)
  so the glass covers about as many pixels however many objects share it. Each object is a
  glass layer of B's input, as the exporter writes it. B (size s on the analytic base, torch
  fp32, one thread; its speed does not depend on its weights) is timed beside the prior, with
  its glass packed into depth peels (ml/models/blocks.glass_slots, the default) and with one
  pass of its per-layer net per object (what configs before packing run).

Warm (one call not counted), median of repeats (fewer at the large sizes); the load average
is recorded, since other work on the machine slows every row.
"""

from __future__ import annotations

import math
from pathlib import Path

from .stats import machine_facts, median_ms, write_results

RESOLUTIONS = ((64, 64), (128, 128), (256, 256), (512, 512), (1024, 1024), (1920, 1080))
REPEATS = {64: 7, 128: 5, 256: 5, 512: 3, 1024: 1, 1920: 1}
OBJECT_COUNTS = (1, 10, 50)
OBJECTS_RESOLUTION = 256
OBJECT_REPEATS = 9  # rounds of the object counts' frames timed side by side
IOR = 1.5
SMALL_SLICES = 1024  # the threads' smallest share before analytic_prior.MIN_RAYS_PER_TASK was raised


def _synthetic():
    from .workspace import tests_module

    return tests_module("synthetic_dataset")


def _frame(width: int, height: int, spheres=None):
    """generator_inputs' arrays of the synthetic frame 0 (its default spheres unless given) and its scene box."""
    import numpy as np

    from ..formats.frames import CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY, SceneBounds, generator_inputs

    synthetic = _synthetic()
    spheres = spheres or synthetic.DEFAULT_SPHERES
    channels, screen, meta, _ = synthetic.render_frame(synthetic.frame_state(0, 0, spheres), width, 1, height)
    frame = {**{k: v.astype(np.float32) for k, v in channels.items()}, **screen,
             CAMERA_VIEW_KEY: np.asarray(meta["camera"]["view"]),
             CAMERA_PROJECTION_KEY: np.asarray(meta["camera"]["projection"])}
    half = synthetic.GROUND_HALF
    bounds = SceneBounds((-half, -half, -0.05), (half, half, 1.6))  # as the synthetic manifest
    return generator_inputs(frame, len(spheres), bounds), bounds


def grid_spheres(count: int) -> list[tuple]:
    """``count`` spheres resting on the ground in a square-ish grid 3 units across, radius 0.62 / sqrt(count)."""
    radius = 0.62 / math.sqrt(count)
    columns = math.ceil(math.sqrt(count))
    rows = math.ceil(count / columns)
    spacing = 3.0 / max(columns, rows)
    spheres = []
    for i in range(count):
        row, column = divmod(i, columns)
        x = (column - (columns - 1) / 2) * spacing if count > 1 else 0.0
        y = (row - (rows - 1) / 2) * spacing if count > 1 else 0.0
        spheres.append((x, y, radius + 0.05, radius, IOR))
    return spheres


def _timed(inputs, bounds, repeats: int) -> float:
    from ..image_space.analytic_prior import prior_channels

    return round(median_ms(lambda: prior_channels(inputs, bounds), repeats, warmup=1), 1)


def _b_ms(inputs, bounds, glass_slots: bool, repeats: int) -> float:
    """ms of B's forward on one frame (torch, one thread), its prior input computed beforehand."""
    import torch

    from ..image_space.analytic_prior import prior_channels
    from ..ml.models.build import build_generator
    from ..ml.models.generator import GeneratorConfig

    torch.set_num_threads(1)
    box = {"min": list(bounds.low), "max": list(bounds.high)}
    model = build_generator(GeneratorConfig.for_size("ssnrb", "s", bounds=box, base="analytic",
                                                     glass_slots=glass_slots)).eval()
    arguments = (torch.from_numpy(inputs["opaque"])[None], torch.from_numpy(inputs["glass"])[None],
                 torch.from_numpy(prior_channels(inputs, bounds)))
    with torch.inference_mode():
        return round(median_ms(lambda: model(*arguments), repeats, warmup=1), 1)


def _interleaved_ms(frames: list, repeats: int) -> list[float]:
    """Median ms of prior_channels on each of ``frames`` ((inputs, bounds)), timed in turn, one call of each a
    round, after a warm round: this machine's speed drifts between phases, so a ratio between frames is read off
    calls made side by side, not off runs minutes apart."""
    import statistics
    import time

    from ..image_space.analytic_prior import prior_channels

    times = [[] for _ in frames]
    for round_ in range(repeats + 1):
        for (inputs, bounds), kept in zip(frames, times):
            start = time.perf_counter()
            prior_channels(inputs, bounds)
            if round_:
                kept.append((time.perf_counter() - start) * 1e3)
    return [round(statistics.median(kept), 1) for kept in times]


def _sliced_ms(inputs, bounds, repeats: int, min_rays: int | None) -> float:
    """ms of the trace (analytic_refraction) with its glass pixels shared out between the threads in slices of at
    least ``min_rays`` (None: analytic_prior.MIN_RAYS_PER_TASK, the choice the two columns compare)."""
    from ..image_space import analytic_prior

    default = analytic_prior.MIN_RAYS_PER_TASK
    analytic_prior.MIN_RAYS_PER_TASK = default if min_rays is None else min_rays
    try:
        return round(median_ms(lambda: analytic_prior.analytic_refraction(inputs, bounds), repeats, warmup=1), 1)
    finally:
        analytic_prior.MIN_RAYS_PER_TASK = default


def _row(inputs, bounds, repeats, **facts) -> dict:
    glass = int((inputs["glass_mask"] > 0.5).sum())
    ms = _timed(inputs, bounds, repeats)
    row = {**facts, "glass_pixels": glass, "glass_layers": int(inputs["glass"].shape[0]), "ms": ms,
           "us_per_glass_pixel": round(1e3 * ms / max(glass, 1), 2), "repeats": repeats,
           "trace_ms": _sliced_ms(inputs, bounds, repeats, None),
           "trace_ms_small_slices": _sliced_ms(inputs, bounds, repeats, SMALL_SLICES)}
    print("  ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    return row


def format_markdown(result: dict) -> str:
    by_resolution, by_objects = result["by_resolution"], result["by_objects"]
    lines = ["# The analytic prior's milliseconds per frame", "",
             "Written by `python -m ssnrb bench prior` (bench/prior_speed.py): image_space/analytic_prior.py, numpy, "
             f"its rays in slices of at least {result['min_rays_per_task']} on up to {result['machine']['cpus']} "
             "threads "
             f"(one per core), warm, median of repeats; load average at the end {result['machine']['load_average']}. "
             "ms: B's prior channels; trace ms: the trace alone (analytic_refraction), with those slices and with "
             f"slices of {SMALL_SLICES} or more (the threads share out smaller frames).", "",
             "| size | glass pixels | ms | µs per glass pixel | trace ms | trace ms, slices of "
             f"{SMALL_SLICES} rays or more |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['width']}x{r['height']} | {r['glass_pixels']} | {r['ms']} | {r['us_per_glass_pixel']} | "
              f"{r['trace_ms']} | {r['trace_ms_small_slices']} |" for r in by_resolution]
    lines += ["", f"Glass objects at {OBJECTS_RESOLUTION}² (each a glass layer; radii 0.62/sqrt(count), so the glass "
              "pixels stay about the same); B: size s, analytic base, torch fp32, one thread. Side by side: the "
              f"median of {OBJECT_REPEATS} rounds that time each count's frame in turn, which the ratios read (the "
              "machine's speed drifts between phases); prior ms: its own run of repeats, as in the table above:", "",
              "| objects | glass pixels | prior ms, side by side | x one object | prior ms | B ms (packed) "
              "| B ms (one pass per object) | prior + B, x one object |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['objects']} | {r['glass_pixels']} | {r.get('ms_side_by_side', 'n/a')} | {r['over_one_object']} "
              f"| {r['ms']} | {r['b_ms']} | {r['b_ms_one_pass_per_object']} | {r['prior_and_b_over_one_object']} |"
              for r in by_objects]
    return "\n".join(lines) + "\n"


def run(args=None) -> int:
    from ..image_space.analytic_prior import MIN_RAYS_PER_TASK

    out = Path(getattr(args, "out", None) or "bench/results")
    by_resolution = []
    for width, height in RESOLUTIONS:
        inputs, bounds = _frame(width, height)
        by_resolution.append(_row(inputs, bounds, REPEATS[width], width=width, height=height))
    by_objects = []
    frames = [_frame(OBJECTS_RESOLUTION, OBJECTS_RESOLUTION, grid_spheres(count)) for count in OBJECT_COUNTS]
    side_by_side = _interleaved_ms(frames, OBJECT_REPEATS)
    for count, (inputs, bounds), ms in zip(OBJECT_COUNTS, frames, side_by_side):
        row = _row(inputs, bounds, REPEATS[OBJECTS_RESOLUTION], objects=count,
                   width=OBJECTS_RESOLUTION, height=OBJECTS_RESOLUTION)
        row["ms_side_by_side"] = ms
        row["b_ms"] = _b_ms(inputs, bounds, True, 3)
        row["b_ms_one_pass_per_object"] = _b_ms(inputs, bounds, False, 1)
        print(f"  B {row['b_ms']} ms packed, {row['b_ms_one_pass_per_object']} ms one pass per object", flush=True)
        by_objects.append(row)
    one = by_objects[0]
    for row in by_objects:
        row["over_one_object"] = round(row["ms_side_by_side"] / one["ms_side_by_side"], 2)
        row["prior_and_b_over_one_object"] = round((row["ms_side_by_side"] + row["b_ms"])
                                                   / (one["ms_side_by_side"] + one["b_ms"]), 2)
    result = {"what": "ms per frame of the analytic prior's channels (image_space/analytic_prior.prior_channels), "
                      "numpy, slices of its rays on one thread per core, warm, median of repeats, on "
                      "tests/synthetic_dataset.py frames; B (size s, analytic base) torch fp32 on one thread",
              "machine": machine_facts(numpy=__import__("numpy").__version__),
              "min_rays_per_task": MIN_RAYS_PER_TASK,
              "by_resolution": by_resolution, "by_objects": by_objects}
    write_results(out, "prior_speed", result, format_markdown(result))
    print(f"-> {out / 'prior_speed.json'}, {out / 'prior_speed.md'}")
    return 0
