"""Seconds per frame of the export's render calls at several resolutions and sample counts.

    ./run ssnrb bench export            -> bench/results/export_speed.json

Data renders (opaque G-buffer, glass layers, targets: one Cycles call, plus the k x screen
texture) are timed separately from the beauty path tracing. Medians over frames after a
warm-up frame, in one process, on the test scene (2 glass objects).
"""

from __future__ import annotations

import json
import platform
import tempfile
from pathlib import Path

import numpy as np


def _export(blend: str, out: Path, resolution: int, frames: int, spp: int | None):
    from ..ssnrb_addon.export import ExportSettings, export_scene
    from ..ssnrb_addon.export_cli import open_scene

    scene, scene_file = open_scene(blend, inside_blender=False)
    settings = ExportSettings(out=str(out), frames=frames, resolution=resolution, spp=spp or 1, beauty=spp is not None)
    timings = []
    export_scene(scene, settings, progress=lambda done, total, t: timings.append(t), scene_file=scene_file)
    return timings[1:]  # the first frame compiles shaders and builds the BVH


def run(out_dir: str = "bench/results", frames: int = 6) -> dict:
    from ..ssnrb_addon.registration import ensure_registered
    from .test_scene import write_test_scene

    ensure_registered()
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
               "scene": "test scene (floor, wall, glass slab, glass sphere, area light), orbit camera",
               "data": {}, "beauty": {}}
    with tempfile.TemporaryDirectory() as tmp:
        blend = write_test_scene(str(Path(tmp) / "scene.blend"), orbit=True)
        for resolution in (64, 128, 256):
            timings = _export(blend, Path(tmp) / f"data{resolution}", resolution, frames, None)
            data = float(np.median([t["data"] + t["screen"] for t in timings]))
            results["data"][str(resolution)] = {"seconds_per_frame": data, "frames_per_second": 1.0 / data,
                                                "data_call": float(np.median([t["data"] for t in timings])),
                                                "screen_call": float(np.median([t["screen"] for t in timings]))}
            print(f"data renders {resolution}^2: {data:.3f} s/frame ({1 / data:.1f} frames/s)")
        for spp in (16, 64, 256):
            timings = _export(blend, Path(tmp) / f"beauty{spp}", 128, 4, spp)
            beauty = float(np.median([t["beauty"] for t in timings]))
            results["beauty"][f"128px_{spp}spp"] = {"seconds_per_frame": beauty}
            print(f"beauty 128^2 at {spp} spp: {beauty:.3f} s/frame")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "export_speed.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out / 'export_speed.json'}")
    return results
