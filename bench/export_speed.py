"""Seconds per frame of the export's render calls at several resolutions and sample counts.

    ./run ssnrb bench export            -> bench/results/export_speed.json

Data renders (opaque G-buffer and targets, the glass layers, the k x screen texture: three
Cycles calls) are timed separately from the beauty path tracing. Medians over frames after a
warm-up frame, in one process, on the test scene (2 glass objects). frames_per_second counts
the render calls only; whole_frame_seconds adds writing the frame (EXR compression, manifest),
and whole_frame_cpu_seconds is the process's CPU time per frame, which other load on the
machine changes less than wall time (the load average is recorded too).
"""

from __future__ import annotations

import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def export_timings(blend: str, out: Path, resolution: int, frames: int, spp: int | None, texture_scale: int = 4,
                   **settings) -> list[dict]:
    """Per frame after the first: the export's seconds per call, whole_frame and whole_frame_cpu; ``spp`` None: no
    beauty; ``settings``: more of ExportSettings."""
    from ..ssnrb_addon.dataset_export import ExportSettings, export_scene
    from ..ssnrb_addon.scene_file import open_scene

    scene, scene_file = open_scene(blend, inside_blender=False)
    settings = ExportSettings(out=str(out), frames=frames, resolution=resolution, texture_scale=texture_scale,
                              spp=spp or 1, beauty=spp is not None, **settings)
    timings = []

    def progress(done, total, seconds_per_call):
        usage = resource.getrusage(resource.RUSAGE_SELF)
        timings.append({**seconds_per_call, "end": time.perf_counter(), "cpu_end": usage.ru_utime + usage.ru_stime})

    export_scene(scene, settings, progress=progress, scene_file=scene_file)
    for previous, current in zip(timings, timings[1:]):
        current["whole_frame"] = current["end"] - previous["end"]
        current["whole_frame_cpu"] = current["cpu_end"] - previous["cpu_end"]
    return timings[1:]  # the first frame compiles shaders and builds the BVH


def _data_row(timings: list[dict]) -> dict:
    def median(key):
        return float(np.median([t[key] for t in timings]))

    calls = float(np.median([t["data"] + t["screen"] for t in timings]))
    return {"seconds_per_frame": calls, "frames_per_second": 1.0 / calls, "data_call": median("data"),
            "screen_call": median("screen"), "whole_frame_seconds": median("whole_frame"),
            "whole_frame_cpu_seconds": median("whole_frame_cpu")}


def run(out_dir: str = "bench/results", frames: int = 10) -> dict:
    from .. import ensure_registered
    from ..ssnrb_addon.scenes.slab_and_sphere import write_test_scene

    ensure_registered()
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
               "scene": "test scene (floor, wall, glass slab, glass sphere, area light), orbit camera",
               "load_average_before": list(os.getloadavg()), "data": {}, "beauty": {}}
    with tempfile.TemporaryDirectory() as tmp:
        blend = write_test_scene(str(Path(tmp) / "scene.blend"), orbit=True)
        # 128 at k = 2 as well: the screen texture is most of a frame's cost at k = 4
        for resolution, texture_scale in ((64, 4), (128, 4), (256, 4), (128, 2)):
            timings = export_timings(blend, Path(tmp) / f"data{resolution}k{texture_scale}", resolution, frames, None,
                              texture_scale)
            key = str(resolution) if texture_scale == 4 else f"{resolution}_k{texture_scale}"
            results["data"][key] = row = _data_row(timings)
            print(f"data renders {resolution}^2, k={texture_scale}: {row['seconds_per_frame']:.3f} s/frame "
                  f"({row['frames_per_second']:.1f} frames/s)")
        for spp in (16, 64, 256):
            timings = export_timings(blend, Path(tmp) / f"beauty{spp}", 128, 4, spp)
            beauty = float(np.median([t["beauty"] for t in timings]))
            results["beauty"][f"128px_{spp}spp"] = {"seconds_per_frame": beauty}
            print(f"beauty 128^2 at {spp} spp: {beauty:.3f} s/frame")
    results["load_average_after"] = list(os.getloadavg())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "export_speed.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out / 'export_speed.json'}")
    return results
