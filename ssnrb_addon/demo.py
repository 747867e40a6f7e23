"""`ssnrb demo`: the built-in scene, exported and trained end to end, with a summary.

Training runs in a child process (as the Bake button does), so torch and Blender never
share one interpreter.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from ..errors import SsnrbError


def _train(dataset: Path, run: Path, method: str, steps: int) -> int:
    command = [sys.executable, "-m", "ssnrb", "train", str(dataset), "--method", method, "--size", "xs",
               "--steps", str(steps), "--out", str(run)]
    if (run / "config.json").exists() or any(run.glob("*.safetensors")):
        command.append("--resume")
    print("$ " + " ".join(command[1:]), flush=True)
    return subprocess.run(command).returncode


def run_demo(out: str, tiny: bool = False) -> int:
    from .export import ExportSettings, export_scene
    from .export_cli import open_scene
    from .scenes.test_scene import write_test_scene
    from tqdm import tqdm

    start = time.perf_counter()
    out_path = Path(out).resolve()
    out_path.mkdir(parents=True, exist_ok=True)
    blend = out_path / "scene.blend"
    if not blend.exists():
        write_test_scene(str(blend), orbit=True)
    scene, scene_file = open_scene(str(blend), inside_blender=False)
    settings = ExportSettings(out=str(out_path / "dataset"), preset="draft",
                              frames=20 if tiny else None, resolution=32 if tiny else None,
                              spp=4 if tiny else None)
    bar = tqdm(unit="frame", desc="export", dynamic_ncols=True)

    def progress(done, total, timings):
        bar.total = total
        bar.update(1)

    summary = export_scene(scene, settings, progress=progress, scene_file=scene_file)
    bar.close()
    print(summary.one_line())

    steps = 60 if tiny else 600
    results = {}
    for method in ("ssnrb", "screen", "uv"):
        code = _train(out_path / "dataset", out_path / "runs" / method, method, steps)
        results[method] = "trained" if code == 0 else f"failed (exit {code})"
    minutes = (time.perf_counter() - start) / 60
    print("\nSSNRB demo summary")
    print(f"  scene    {blend}")
    print(f"  dataset  {out_path / 'dataset'}  ({summary.one_line()})")
    for method, status in results.items():
        print(f"  B/{method:<6} {status}: {out_path / 'runs' / method}")
    print("  not yet built: the neural renderer R, the Table-1 evaluation report and the speed-accuracy chart")
    print(f"  took {minutes:.1f} min")
    if any(status != "trained" for status in results.values()):
        raise SsnrbError("training failed for " + ", ".join(m for m, s in results.items() if s != "trained"))
    return 0
