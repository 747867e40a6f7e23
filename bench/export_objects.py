"""Seconds per export frame against the number of glass objects, the glass layers traced or rendered.

    ./run ssnrb bench export-objects [--counts 1 10 50] [--frames 5] [--res 64]
        -> bench/results/export_objects.{json,md}

The scene is failure_cases.spheres_scene: ``count`` glass spheres in front of the checker wall,
sized so that together they cover about as much of the frame however many they are. Each count
is exported with its glass layers ray-cast on the meshes (glass_layers.py; the default above
render.RENDERED_UP_TO_OBJECTS glass objects) and rendered by Cycles (a view layer per object), each with data renders only (the glass layers are
what changes with the objects) and as the Bake exports a frame (the draft preset's 16-spp beauty
too; no test references). Medians over the frames after the first, which compiles shaders and
builds the BVH; whole_frame adds writing the frame (its glass layers as depth peels, formats/glass_peels.py). Each
way of exporting runs the counts back to back. The preview's data call (EEVEE's G-buffers at
256x144, 1 sample, as Preview Refraction renders them; the second of two calls) is timed the same two
ways: rendered, EEVEE needs two view layers per glass object.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .export_speed import export_timings
from .stats import folder_bytes, write_results

SURFACES = ("traced", "rendered")
DRAFT_SPP = 16  # vocabulary.PRESETS["draft"]
KEYS = SURFACES + tuple(f"{surfaces}_with_beauty" for surfaces in SURFACES)


PREVIEW_SIZE = (256, 144)


def _preview_data_seconds(blend: str, glass_surfaces: str) -> float:
    """Seconds of the preview's data call (render.FrameRenderer.render_preview's first), its second run."""
    import bpy

    from ..ssnrb_addon import blender_compat, render_modes
    from ..ssnrb_addon.render import FrameRenderer, RenderJob
    from ..ssnrb_addon.roles import gather_roles
    from ..ssnrb_addon.scene_file import open_scene
    from ..ssnrb_addon.scratch import Scratch

    scene, _ = open_scene(blend, inside_blender=False)
    roles = gather_roles(scene)
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, roles, [0.0, 0.0, 0.0])
        render_modes.instrument_world(scratch, scene)
        job = RenderJob(PREVIEW_SIZE[0], 1, 1, False, False, engine=blender_compat.EEVEE_ENGINE,
                        height=PREVIEW_SIZE[1], glass_surfaces=glass_surfaces)
        renderer = FrameRenderer(scratch, scene, roles, job, [0.0, 0.0, 0.0])
        bpy.context.view_layer.update()
        seconds = [renderer.render_preview(compare=False, samples=1)[1]["seconds"]["data"] for _ in range(2)]
    return float(seconds[-1])


def _glass_pixels(dataset: Path, frames: int) -> float:
    """Mean over frames of the pixels some glass layer covers."""
    from ..formats.frames import load_frame

    counts = []
    for index in range(frames):
        frame = load_frame(dataset, index)
        covered = np.any([frame[name] > 0.5 for name in frame if name.endswith(".coverage") and name != "opaque.coverage"], 0)
        counts.append(float(covered.sum()))
    return float(np.mean(counts))


def _megabytes_per_frame(dataset: Path, frames: int) -> float:
    """The dataset folder's bytes over its frames (the frames, and the glass triangles written once per object)."""
    return folder_bytes(dataset) / frames / 1e6


def format_markdown(result: dict) -> str:
    lines = ["# Export seconds per frame against glass objects", "",
             f"`./run ssnrb bench export-objects` at {result['resolution']}² on failure_cases.spheres_scene, median of "
             f"{result['frames'] - 1} frames after the first; load average before "
             f"{result['load_average_before'][0]:.2f}. Seconds per whole frame (render calls, glass trace, writing it), "
             "and that over one object's.", "",
             "| glass objects | glass pixels | data, traced | data, rendered | with beauty, traced | with beauty, rendered "
             "| preview data call, traced | rendered | MB per frame |",
             "|---|---|---|---|---|---|---|---|---|"]
    for count, row in result["counts"].items():
        cells = [f"{row[key]['whole_frame']:.3f} s ({row[key]['over_one_object']:.2f}x)" for key in
                 ("traced", "rendered", "traced_with_beauty", "rendered_with_beauty")]
        cells += [f"{row[f'preview_data_{surfaces}']:.2f} s" for surfaces in SURFACES]
        cells.append(f"{row['megabytes_per_frame']:.3f}" if "megabytes_per_frame" in row else "")
        lines.append(f"| {count} | {row['glass_pixels']:.0f} | " + " | ".join(cells) + " |")
    lines += ["", "data: the data renders only; with beauty: as the Bake exports a frame (the draft's "
              f"{DRAFT_SPP}-spp beauty too). traced: the glass layers ray-cast on the meshes (the export's default "
              "above 2 glass objects); rendered: a "
              "Cycles view layer per glass object. The preview's data call: EEVEE's G-buffers at "
              f"{PREVIEW_SIZE[0]}x{PREVIEW_SIZE[1]}, 1 sample, the second of two calls (rendered: two EEVEE view layers "
              "per glass object). MB per frame: the traced data-only dataset's folder over its frames."]
    return "\n".join(lines) + "\n"


def run(args=None) -> int:
    from .. import ensure_registered
    from ..ssnrb_addon.scenes.failure_cases import spheres_scene

    counts, frames, resolution = args.counts or [1, 10, 50], args.frames or 5, args.res or 64
    ensure_registered()
    result = {"resolution": resolution, "frames": frames,
              "load_average_before": list(os.getloadavg()), "counts": {}}
    with tempfile.TemporaryDirectory() as tmp:
        blends = {count: spheres_scene(Path(tmp) / f"spheres{count}.blend", count) for count in counts}
        rows = {count: {} for count in counts}
        # each way of exporting runs the counts one after the other, so the ratios compare runs a minute apart,
        # not the phases this machine's speed drifts through over the whole bench
        for surfaces in SURFACES:
            for beauty in (False, True):
                key = surfaces + ("_with_beauty" if beauty else "")
                for count in counts:
                    timings = export_timings(blends[count], Path(tmp) / f"spheres{count}_{key}", resolution, frames,
                                             DRAFT_SPP if beauty else None, reference_spp=0, glass_surfaces=surfaces)
                    rows[count][key] = {name: float(np.median([t[name] for t in timings]))
                                        for name in ("data", "whole_frame")}
                    print(f"{count} glass objects, {key}: {rows[count][key]['whole_frame']:.3f} s/frame "
                          f"(data call {rows[count][key]['data']:.3f} s)", flush=True)
        for surfaces in SURFACES:
            for count in counts:
                rows[count][f"preview_data_{surfaces}"] = _preview_data_seconds(blends[count], surfaces)
                print(f"{count} glass objects, preview data call, {surfaces}: "
                      f"{rows[count][f'preview_data_{surfaces}']:.2f} s", flush=True)
        for count in counts:
            rows[count]["glass_pixels"] = _glass_pixels(Path(tmp) / f"spheres{count}_traced", frames)
            rows[count]["megabytes_per_frame"] = _megabytes_per_frame(Path(tmp) / f"spheres{count}_traced", frames)
            result["counts"][str(count)] = rows[count]
    first = result["counts"][str(counts[0])]
    for row in result["counts"].values():
        for key in KEYS:
            row[key]["over_one_object"] = row[key]["whole_frame"] / first[key]["whole_frame"]
    result["load_average_after"] = list(os.getloadavg())
    write_results(Path(args.out), "export_objects", result, format_markdown(result))
    print(format_markdown(result))
    return 0
