"""Speed of the independent reference tracer (tests/reference_tracer.py): ``python -m ssnrb bench tracer``.

    python -m ssnrb bench tracer [--out bench/results]   -> bench/results/tracer_speed.json

The tracer is the reference of the refraction tests, which trace images of a smooth
icosphere above a ground slab; its speed keeps those tests short, so it is measured here
rather than asserted in a test. Cases: that 64x64 image (the box-culled path, median of a
few repeats after a warm-up) and a 16x16 crop of it through the brute-force path, which
tests every triangle and is kept for cross-checks. Also checked: both paths agree there.
"""

from __future__ import annotations

import json
import platform
from pathlib import Path

RESULT_JSON = "tracer_speed.json"
REPEATS = 5


def _reference_tracer():
    from .workspace import tests_module

    return tests_module("reference_tracer")


def _sphere_over_ground(rt, size: int):
    """The smooth sphere image of tests/test_reference_tracer.py: (scene, origin, directions (size, size, 3))."""
    import numpy as np
    import trimesh

    from ..formats.camera import camera_ray_directions

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    sphere.apply_translation((0.0, 0.0, 1.5))
    ground = trimesh.creation.box(extents=(40.0, 40.0, 0.1))
    ground.apply_translation((0.0, 0.0, -0.05))
    theta, phi = np.radians(30.0), np.radians(20.0)
    target = np.array([0.0, 0.0, 1.0])
    location = target + 5.0 * np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    view, projection = rt.camera_matrices(location, target, (0.0, 0.0, 1.0), np.radians(50.0), 1.0, 0.1, 100.0)
    origin, directions = camera_ray_directions(view, projection, size, size)
    return rt.Scene([(sphere, 1.5, True)], [ground]), origin, directions


def _median_seconds(function, repeats: int) -> float:
    """One warm-up call, then the median of ``repeats`` (ml/eval/timing), in seconds."""
    from ..ml.eval.timing import median_ms

    return median_ms(function, repeats, warmup=1) / 1e3


def run(args=None) -> int:
    import numpy as np

    import os

    rt = _reference_tracer()
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    out = Path(getattr(args, "out", None) or "bench/results")
    scene, origin, directions = _sphere_over_ground(rt, 64)
    accelerated = _median_seconds(lambda: rt.trace_refraction(origin, directions, None, None, scene=scene), REPEATS)
    crop = directions[24:40, 24:40]
    brute = _median_seconds(lambda: rt.trace_refraction(origin, crop, None, None, scene=scene, accelerate=False), 1)
    fast = rt.trace_refraction(origin, crop, None, None, scene=scene)
    slow = rt.trace_refraction(origin, crop, None, None, scene=scene, accelerate=False)
    agree = bool(np.array_equal(fast["valid"], slow["valid"]) and
                 np.allclose(np.nan_to_num(fast["position"]), np.nan_to_num(slow["position"]), atol=1e-12))
    result = {
        "what": "seconds per image of tests/reference_tracer.py: smooth icosphere (subdivisions 4) over a ground "
                "slab, IOR 1.5, one ray per pixel centre, median of repeats after a warm-up",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version(), "load_average_before": load_before},
        "triangles": int(scene.count),
        "box_culled_64x64_seconds": round(accelerated, 4), "box_culled_repeats": REPEATS,
        "brute_force_16x16_seconds": round(brute, 4),
        "brute_force_rays_per_second": round(crop.shape[0] * crop.shape[1] / brute, 1),
        "box_culled_rays_per_second": round(64 * 64 / accelerated, 1),
        "paths_agree_on_the_16x16_crop": agree,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULT_JSON).write_text(json.dumps(result, indent=1) + "\n")
    print(f"reference tracer, {result['triangles']} triangles: 64x64 box-culled {accelerated:.3f} s, 16x16 brute "
          f"force {brute:.3f} s (paths agree: {agree}) -> {out / RESULT_JSON}")
    return 0 if agree else 1


if __name__ == "__main__":
    raise SystemExit(run())
