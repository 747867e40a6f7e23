"""`ssnrb demo`: the built-in bunny scene, exported, trained and evaluated end to end.

Training and evaluation run as child processes (as the Bake button does), so torch and
Blender never share one interpreter, and every step resumes when the demo is re-run.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import SsnrbError


@dataclass
class DemoPlan:
    frames: int
    resolution: int
    spp: int
    size: str
    b_steps: int
    r_steps: int


FULL = DemoPlan(frames=128, resolution=64, spp=16, size="s", b_steps=800, r_steps=500)
TINY = DemoPlan(frames=20, resolution=32, spp=4, size="xs", b_steps=60, r_steps=40)
GENERATOR_METHODS = ("ssnrb", "screen", "uv")


def _child(args: list[str], log: Path) -> None:
    command = [sys.executable, "-m", "ssnrb", *args]
    print("$ python -m ssnrb " + " ".join(args), flush=True)
    with open(log, "ab") as handle:
        handle.write(("$ " + " ".join(command) + "\n").encode())
        handle.flush()
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        assert process.stdout is not None
        for line in process.stdout:  # shows tqdm's progress and keeps a log
            sys.stdout.buffer.write(line)
            sys.stdout.flush()
            handle.write(line)
        code = process.wait()
    if code != 0:
        raise SsnrbError(f"`python -m ssnrb {' '.join(args)}` failed (exit {code}); see {log}")


def _resume_flag(run: Path) -> list[str]:
    return ["--resume"] if any(run.glob("step_*.json")) else []


def run_demo(out: str, tiny: bool = False) -> int:
    from tqdm import tqdm

    from .dataset_export import ExportSettings, export_scene
    from .scene_file import open_scene
    from .scenes.builtin import write_template

    plan = TINY if tiny else FULL
    start = time.perf_counter()
    root = Path(out).resolve()
    root.mkdir(parents=True, exist_ok=True)
    log = root / "demo.log"
    blend = root / "bunny.blend"
    if not blend.exists():
        print(f"building the built-in 'bunny' scene -> {blend}", flush=True)
        write_template("bunny", str(blend))
    scene, scene_file = open_scene(str(blend), inside_blender=False)
    dataset = root / "dataset"
    settings = ExportSettings(out=str(dataset), preset="draft", frames=plan.frames, resolution=plan.resolution,
                              spp=plan.spp)
    bar = None

    def progress(done, total, timings):
        nonlocal bar
        if bar is None:  # made here, so that it writes to the terminal export_scene keeps for Python
            bar = tqdm(total=total, unit="frame", desc="export", dynamic_ncols=True)
        bar.update(1)
        if done == total:  # while export_scene still holds the terminal's stream for sys.stderr
            bar.close()

    try:
        exported = export_scene(scene, settings, progress=progress, scene_file=scene_file)
    finally:
        if bar is not None:
            bar.close()
    print(exported.one_line(), flush=True)

    runs = root / "runs"
    budget = ["--size", plan.size, "--device", "auto"]
    for method in GENERATOR_METHODS:  # the methods compared as trained, so no gate swaps one for the prior
        run = runs / f"B_{method}"
        _child(["train", str(dataset), "--method", method, "--steps", str(plan.b_steps), "--out", str(run), *budget,
                "--no-gate", *_resume_flag(run)], log)
    renderers = [("glassnet", None)] + [(m, runs / f"B_{m}") for m in GENERATOR_METHODS]
    for name, generator in renderers:
        run = runs / f"R_{name}"
        source = ["--generator", str(generator)] if generator else []
        _child(["train-renderer", str(dataset), *source, "--steps", str(plan.r_steps), "--out", str(run), *budget,
                *_resume_flag(run)], log)
    report = root / "report"
    _child(["evaluate", *[str(runs / f"R_{name}") for name, _ in renderers], "--data", str(dataset),
            "--out", str(report)], log)

    minutes = (time.perf_counter() - start) / 60
    print("\nSSNRB demo summary")
    print(f"  scene    {blend}")
    print(f"  dataset  {dataset} ({exported.one_line()})")
    print(f"  runs     {runs} (B: {', '.join(GENERATOR_METHODS)}; R: {', '.join(n for n, _ in renderers)})")
    print(f"  report   {report} (table.md, table.csv, report.json, figure.png)")
    print(f"  log      {log}")
    print(f"  took {minutes:.1f} min")
    return 0
