"""Speed of the analytic prior in numpy (the Blender preview's) next to torch: ``python -m ssnrb bench prior``.

    python -m ssnrb bench prior [--out bench/results]   -> bench/results/numpy_analytic.json

The preview of a B trained on the analytic base computes the prior of every frame in
numpy (ssnrb_addon/numpy_analytic.py) before B runs; training computes it in torch
(ml/refraction/prior.py). Both are timed here on one thread, warm (a first call not
counted), median of repeats, on the two-sphere frame of tests/synthetic_dataset.py at
64, 128 and 256 pixels. The cost grows with the glass pixels, recorded beside each time.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

RESULT_JSON = "numpy_analytic.json"
RESOLUTIONS = (64, 128, 256)
REPEATS = {64: 7, 128: 5, 256: 3}


def _synthetic_frame(resolution: int):
    """generator_inputs' arrays of the synthetic dataset's frame 0 at ``resolution`` and its scene box."""
    import numpy as np

    tests = Path(__file__).resolve().parents[1] / "tests"
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    import synthetic_dataset as synthetic

    from ..formats.frames import CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY, SceneBounds, generator_inputs

    channels, screen, meta, _ = synthetic.render_frame(synthetic.frame_state(0, 0), resolution, 1)
    frame = {**{k: v.astype(np.float32) for k, v in channels.items()}, **screen,
             CAMERA_VIEW_KEY: np.asarray(meta["camera"]["view"]),
             CAMERA_PROJECTION_KEY: np.asarray(meta["camera"]["projection"])}
    half = synthetic.GROUND_HALF
    bounds = SceneBounds((-half, -half, -0.05), (half, half, 1.6))  # as the synthetic manifest
    return generator_inputs(frame, len(synthetic.DEFAULT_SPHERES), bounds), bounds


def _median_ms(function, repeats: int) -> float:
    """One warm-up call, then the median of ``repeats`` (ml/eval/timing), to 0.1 ms."""
    from ..ml.eval.timing import median_ms

    return round(median_ms(function, repeats, warmup=1), 1)


def run(args=None) -> int:
    import numpy as np
    import torch

    from ..ml.refraction import prior as torch_prior
    from ..ssnrb_addon import numpy_analytic

    torch.set_num_threads(1)
    out = Path(getattr(args, "out", None) or "bench/results")
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    rows = []
    for resolution in RESOLUTIONS:
        inputs, bounds = _synthetic_frame(resolution)
        batch = {name: torch.from_numpy(np.asarray(inputs[name]))[None] for name in ("opaque", "glass", "V", "P")}
        numpy_ms = _median_ms(lambda: numpy_analytic.prior_channels(inputs, bounds), REPEATS[resolution])
        torch_ms = _median_ms(lambda: torch_prior.prior_channels(batch, bounds), REPEATS[resolution])
        difference = float(np.abs(numpy_analytic.prior_channels(inputs, bounds)
                                  - torch_prior.prior_channels(batch, bounds).numpy()).max())
        rows.append({"resolution": resolution, "glass_pixels": int((inputs["glass_mask"] > 0.5).sum()),
                     "numpy_ms": numpy_ms, "torch_ms": torch_ms, "numpy_over_torch": round(numpy_ms / torch_ms, 2),
                     "repeats": REPEATS[resolution], "max_channel_difference": difference})
        print(f"{resolution}x{resolution}: numpy {numpy_ms} ms, torch {torch_ms} ms "
              f"({rows[-1]['glass_pixels']} glass pixels)")
    result = {
        "what": "ms per frame of the analytic prior's 9 channels (prior_channels): numpy "
                "(ssnrb_addon/numpy_analytic.py, the Blender preview's) and torch (ml/refraction/prior.py), one thread, "
                "warm, median of repeats, on frame 0 of tests/synthetic_dataset.py (two glass spheres over a ground)",
        "machine": {"cpu": platform.machine(), "cores": os.cpu_count(), "python": platform.python_version(),
                    "numpy": np.__version__, "torch": torch.__version__, "load_average_before": load_before,
                    "load_average_after": os.getloadavg() if hasattr(os, "getloadavg") else None},
        "rows": rows,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULT_JSON).write_text(json.dumps(result, indent=1) + "\n")
    print(f"-> {out / RESULT_JSON}")
    return 0
