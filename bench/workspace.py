"""The benchmarks' shared work folder: built-in scene -> dataset -> trained runs, each cached.

    work = Workspace("bench/work")
    blend = work.scene("bunny")                       # work/scenes/bunny.blend
    data = work.dataset(blend, "bunny_draft")         # work/data/bunny_draft (draft preset)
    work.train([TrainJob(data, work.run_dir("pareto", "ssnrb_s"), "ssnrb", "s", steps=400)])

Every step runs the public CLI (``python -m ssnrb ...``) in a child process with an
argument list, as a user would, and is skipped or resumed when its output already exists
(the exporter skips finished frames, the trainer resumes from its last checkpoint and
stops at once when the budget is spent). So ``bench pareto`` and ``bench stability``
share one bunny dataset and the runs trained on it, and a second call only re-scores.

Training jobs run ``workers`` at a time, each with one torch thread: on a 2-core machine
two one-thread trainings finish sooner than two two-thread trainings in a row (small
convolutions do not scale to a second thread, and two processes of two threads each
oversubscribe the cores many times over). Each child's output goes to ``<out>.log``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SsnrbError

DEFAULT_WORK = "bench/work"
LOG_TAIL_LINES = 30


def ssnrb_command(*arguments) -> list[str]:
    return [sys.executable, "-m", "ssnrb", *(str(a) for a in arguments)]


def run_logged(command: list[str], log_path: Path, threads: int = 1) -> None:
    """Run ``command`` (no shell) with ``threads`` torch/OpenMP threads; its output to ``log_path``."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w", encoding="utf-8") as log:
        done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    if done.returncode != 0:
        tail = log_path.read_text(encoding="utf-8", errors="replace").splitlines()[-LOG_TAIL_LINES:]
        raise SsnrbError(f"{' '.join(command[2:])} failed (exit {done.returncode}); its log {log_path} ends:\n"
                         + "\n".join(tail))


def child_lines(module: str, arguments: list, mark: str, what: str):
    """Run ``python -m module arguments`` (a bench's fresh Blender process); yield, as it prints them, the
    rest of each line that starts with ``mark``. A failed child (or one that printed no such line) raises
    with its output's tail, naming ``what``."""
    import collections

    tail = collections.deque(maxlen=60)
    found = 0
    with subprocess.Popen([sys.executable, "-m", module, *map(str, arguments)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True) as child:
        for line in child.stdout:
            if line.startswith(mark):
                found += 1
                yield line[len(mark):].rstrip("\n")
            else:
                tail.append(line)
    if child.returncode or not found:
        raise RuntimeError(f"{what} failed (exit {child.returncode}):\n{''.join(tail)[-4000:]}")


def child_result(module: str, arguments: list, mark: str, what: str):
    """The JSON of the first ``mark`` line of ``python -m module arguments`` (see child_lines)."""
    import json

    return json.loads(next(iter(list(child_lines(module, arguments, mark, what)))))


@dataclass
class TrainJob:
    """One ``ssnrb train`` run; ``extra`` holds further CLI flags (e.g. ``("--architecture", "crystalnet")``).
    The benches measure the trained network itself, so the run ships it (``--no-gate``) unless ``gate``."""

    dataset: Path
    out: Path
    method: str
    size: str
    steps: int
    seed: int = 0
    batch_size: int = 4
    lr: float = 2e-3
    extra: tuple = field(default_factory=tuple)
    gate: bool = False

    def command(self) -> list[str]:
        return ssnrb_command("train", self.dataset, "--method", self.method, "--size", self.size,
                             "--steps", self.steps, "--seed", self.seed, "--batch-size", self.batch_size,
                             "--lr", self.lr, "--device", "cpu", "--out", self.out, "--resume",
                             *(() if self.gate else ("--no-gate",)), *self.extra)


@dataclass
class RendererJob:
    """One ``ssnrb train-renderer`` run (``generator`` None: GlassNet, no R-buffer)."""

    dataset: Path
    out: Path
    steps: int
    generator: Path | None = None
    rbuffer_source: str = "predicted"
    size: str = "s"
    seed: int = 0
    batch_size: int = 4
    lr: float = 2e-3
    extra: tuple = field(default_factory=tuple)

    def command(self) -> list[str]:
        generator = ("--generator", self.generator, "--rbuffer-source", self.rbuffer_source) if self.generator else ()
        return ssnrb_command("train-renderer", self.dataset, *generator, "--size", self.size, "--steps", self.steps,
                             "--seed", self.seed, "--batch-size", self.batch_size, "--lr", self.lr,
                             "--device", "cpu", "--out", self.out, "--resume", *self.extra)


class Workspace:
    def __init__(self, root: str | os.PathLike = DEFAULT_WORK, workers: int = 2, progress=print):
        self.root = Path(root)
        self.workers = max(1, workers)
        self.progress = progress or (lambda *args: None)

    def run_dir(self, *parts: str) -> Path:
        return self.root.joinpath("runs", *parts)

    def scene(self, template: str = "bunny", uv: str = "atlas", name: str | None = None,
              builder=None) -> Path:
        """A built-in template scene (``scene new``), or ``builder(path)`` for a bench-made one."""
        path = self.root / "scenes" / f"{name or template + ('' if uv == 'atlas' else '_' + uv)}.blend"
        if not path.is_file():
            self.progress(f"scene {path.name}")
            if builder is not None:
                builder(path)
            else:
                run_logged(ssnrb_command("scene", "new", "--template", template, "--uv", uv, "--out", path),
                           path.with_suffix(".log"))
        return path

    def dataset(self, blend: Path, name: str, preset: str = "draft", **options) -> Path:
        """Export ``blend`` (``export --preset``; options as CLI flags, e.g. frames=48, no_beauty=True)."""
        out = self.root / "data" / name
        if not _export_finished(out):
            self.progress(f"export {name}")
            flags = []
            for key, value in options.items():
                flag = "--" + key.replace("_", "-")
                if value is True:
                    flags.append(flag)
                elif value not in (None, False):
                    flags += [flag, value]
            run_logged(ssnrb_command("export", blend, "--out", out, "--preset", preset, *flags),
                       self.root / "data" / f"{name}.log", threads=2)
        return out

    def train(self, jobs: list) -> None:
        """Run TrainJob / RendererJob list, ``workers`` at a time; finished runs return at once."""
        def one(job):
            self.progress(f"train {job.out.relative_to(self.root) if job.out.is_relative_to(self.root) else job.out}")
            run_logged(job.command(), job.out.parent / f"{job.out.name}.log", threads=1)

        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            for future in [pool.submit(one, job) for job in jobs]:
                future.result()


def _export_finished(out: Path) -> bool:
    from ..formats import contract

    try:
        manifest = contract.read_manifest(out)
    except (SsnrbError, OSError):
        return False
    return len(contract.done_frames(manifest)) == manifest["settings"]["frames"]


def tests_module(name: str):
    """A module of tests/ imported by name: the independent references some benches time or render with
    (tests/synthetic_dataset.py's exact scenes, tests/reference_tracer.py's mesh tracer)."""
    import importlib

    tests = Path(__file__).resolve().parents[1] / "tests"
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    return importlib.import_module(name)
