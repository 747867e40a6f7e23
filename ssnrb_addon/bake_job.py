"""The Bake pipeline as child processes: export, training, then the ONNX export, polled without blocking.

Nothing here imports bpy or torch (Blender's Python has no torch; the trainer Python has
it): the operator (a timer-driven modal) and `ssnrb bake` both
drive a BakeJob. Progress is read from the files the children write anyway (the
dataset manifest, the trainer's log.jsonl), so a child needs no extra protocol, and a
later Bake resumes from the same files after a cancel or a crash.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SsnrbError
from ..formats import run_folder
from . import package_root

# What the trainer Python needs (pinned as in requirements.lock; tests/test_trainer_setup.py checks),
# and the modules that prove it is there. Set up trainer installs exactly these.
TRAINER_REQUIREMENTS = ("torch==2.13.0", "numpy==1.26.4", "OpenEXR==3.5.3", "safetensors==0.8.0", "tqdm==4.70.1",
                        "onnx==1.23.2")
TRAINER_MODULES = ("torch", "safetensors", "OpenEXR", "onnx")
TORCH_INSTALL_HINT = "{python} -m pip install " + " ".join(TRAINER_REQUIREMENTS)


def package_parent() -> Path:
    """The folder that holds the `ssnrb` package, for a child's PYTHONPATH."""
    package = package_root.folder()  # not resolved: a link named ssnrb counts
    if package.name != "ssnrb":
        raise SsnrbError(f"the SSNRB package folder is named {package.name!r}; child processes import it as "
                         f"'ssnrb', so install the extension zip or link the folder as ssnrb")
    return package.parent


def child_environment() -> dict:
    env = dict(os.environ)
    parent = str(package_parent())
    env["PYTHONPATH"] = parent + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


BUNDLED_MODULES = ("OpenEXR", "onnxruntime", "tqdm")  # what the zip's wheels give a stock Blender


def blender_side_environment() -> dict:
    """child_environment() plus the folders this Python imports the zip's wheels from: an export
    child started as ``python -m ssnrb`` (the bpy module, no blender binary) then finds them as
    Blender itself does. Only for Blender-side children; the trainer has its own packages."""
    import importlib.util

    env = child_environment()
    folders = []
    for name in BUNDLED_MODULES:
        spec = importlib.util.find_spec(name)
        origin = getattr(spec, "origin", None) if spec is not None else None
        for entry in sys.path:
            if origin and entry and origin.startswith(entry.rstrip(os.sep) + os.sep) and entry not in folders:
                folders.append(entry)
                break
    if folders:
        env["PYTHONPATH"] = os.pathsep.join([env["PYTHONPATH"], *folders])
    return env


_torch_checked: dict[str, str | None] = {}


def torch_problem(python: str) -> str | None:
    """None if `python -c 'import torch'` works, else the message to show the user."""
    if python not in _torch_checked:
        try:
            result = subprocess.run([python, "-c", "import " + ", ".join(TRAINER_MODULES)], capture_output=True,
                                    text=True, timeout=120, env=child_environment())
            ok = result.returncode == 0
            detail = result.stderr.strip().splitlines()[-1] if result.stderr.strip() else ""
        except (OSError, subprocess.TimeoutExpired) as error:
            ok, detail = False, str(error)
        _torch_checked[python] = None if ok else (
            f"the trainer Python {python} cannot import torch, safetensors, OpenEXR or onnx ({detail}); install "
            f"them with: "
            + TORCH_INSTALL_HINT.format(python=python) + " — or set another interpreter in the SSNRB add-on "
            "preferences (or press Set up trainer there)")
    return _torch_checked[python]


def export_command(blend: str, dataset: str, export_args: list[str], blender_binary: str | None) -> list[str]:
    if blender_binary:
        return [blender_binary, "-b", blend, "-c", "ssnrb", "export", "--out", dataset, *export_args]
    return [sys.executable, "-m", "ssnrb", "export", blend, "--out", dataset, *export_args]


def train_command(python: str, dataset: str, run: str, train_args: list[str]) -> list[str]:
    resume = ["--resume"] if run_folder.list_checkpoints(run) else []
    return [python, "-m", "ssnrb", "train", dataset, "--out", run, *train_args, *resume]


def onnx_command(python: str, run: str) -> list[str]:
    """Write the run's trained B as RUN/generator.onnx: what the preview runs, with no torch in Blender."""
    return [python, "-m", "ssnrb", "onnx", run, "--out", str(run_folder.onnx_path(run, "generator"))]


@dataclass
class Step:
    phase: str
    command: list[str]
    log_path: Path
    total: int | None = None
    environment: dict | None = None  # None: child_environment()


@dataclass
class BakeStatus:
    state: str = "idle"          # idle, running, done, failed, cancelled
    phase: str = ""
    done: int = 0
    total: int = 0
    loss: float | None = None
    eta_seconds: float | None = None
    message: str = ""
    log_path: str = ""

    @property
    def fraction(self) -> float:
        return self.done / self.total if self.total else 0.0

    def one_line(self) -> str:
        parts = [f"{self.phase} {self.done}/{self.total}" if self.total else self.phase]
        if self.loss is not None:
            parts.append(f"loss {self.loss:.4f}")
        if self.eta_seconds is not None:
            parts.append(f"ETA {int(self.eta_seconds // 60)}:{int(self.eta_seconds % 60):02d}")
        return ", ".join(p for p in parts if p)


def _tail(path: Path, lines: int = 12) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def _export_done(dataset: Path) -> tuple[int, int]:
    try:
        manifest = json.loads((dataset / "dataset.json").read_text())
        frames = manifest["frames"].values()
        return sum(f.get("status") == "done" for f in frames), len(manifest["frames"])
    except (OSError, ValueError, KeyError, AttributeError):
        return 0, 0


@dataclass(kw_only=True)
class ChildSteps:
    """Child processes run one after another, each with its log file, polled without blocking.

    A subclass says how far the running step has got (``_progress``) and what success means
    (``_finished``); a failed step's message names its phase, exit code and log, with the log's tail.
    """

    steps: list[Step]
    logs_dir: Path
    status: BakeStatus = field(default_factory=BakeStatus)
    _index: int = -1
    _process: subprocess.Popen | None = None
    _log_handle = None
    _started: float = 0.0
    _first: tuple[float, int] | None = None
    phase_seconds: dict[str, float] = field(default_factory=dict)  # each finished step's wall time

    def phases_line(self) -> str:
        """Where the minutes went (e.g. "export 312 s, train 95 s, onnx 4 s"), said when the job ends."""
        return ", ".join(f"{phase} {seconds:.0f} s" for phase, seconds in self.phase_seconds.items())

    def start(self) -> None:
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        self.status = BakeStatus(state="running")
        self._advance()

    def _advance(self) -> None:
        self._close_log()
        if 0 <= self._index < len(self.steps):
            phase = self.steps[self._index].phase
            self.phase_seconds[phase] = self.phase_seconds.get(phase, 0.0) + time.monotonic() - self._started
        self._index += 1
        if self._index >= len(self.steps):
            self.status.state, self.status.message = self._finished()
            return
        step = self.steps[self._index]
        self._log_handle = open(step.log_path, "ab")
        # a process group of its own, so a cancel reaches the child's own children too
        group = ({"creationflags": subprocess.CREATE_NEW_PROCESS_GROUP} if os.name == "nt"
                 else {"start_new_session": True})
        self._process = subprocess.Popen(step.command, stdout=self._log_handle, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, env=step.environment or child_environment(),
                                         **group)
        self._started, self._first = time.monotonic(), None
        self.status.phase, self.status.log_path = step.phase, str(step.log_path)
        self.status.done, self.status.total, self.status.loss, self.status.eta_seconds = 0, step.total or 0, None, None

    def _close_log(self) -> None:
        if self._log_handle is not None:
            self._log_handle.close()
            self._log_handle = None

    def _progress(self, step: Step) -> None:
        """Update ``self.status`` (done, total, loss) from what the running step has written."""

    def _finished(self) -> tuple[str, str]:
        """(state, message) once every step exited with 0."""
        return "done", "finished"

    def _failure_message(self, step: Step, code: int) -> str:
        return f"{step.phase} failed (exit {code}); log: {step.log_path}\n{_tail(step.log_path)}"

    def poll(self) -> BakeStatus:
        if self.status.state != "running" or self._process is None:
            return self.status
        step = self.steps[self._index]
        self._progress(step)
        self._update_eta()
        code = self._process.poll()
        if code is None:
            return self.status
        if code == 0:
            self._advance()
        else:
            self._close_log()
            self.status.state = "failed"
            self.status.message = self._failure_message(step, code)
        return self.status

    def _update_eta(self) -> None:
        now, done, total = time.monotonic(), self.status.done, self.status.total
        if self._first is None:
            self._first = (now, done)
            return
        started_at, started_done = self._first
        if total and done > started_done:
            rate = (done - started_done) / (now - started_at)
            self.status.eta_seconds = max(total - done, 0) / rate

    def cancel(self, grace_seconds: float = 5.0) -> BakeStatus:
        """SIGINT first (the trainer checkpoints on it), SIGKILL after the grace period (Windows: Ctrl+Break, kill)."""
        process = self._process
        if process is not None and process.poll() is None:
            if os.name == "nt":  # no SIGINT to a group on Windows: Ctrl+Break ends the child, and the next
                # Bake resumes from its last periodic checkpoint (untested here: no Windows machine)
                process.send_signal(signal.CTRL_BREAK_EVENT)
            else:
                os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(timeout=grace_seconds)
            except subprocess.TimeoutExpired:
                if os.name == "nt":
                    process.kill()
                else:
                    os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        self._close_log()
        if self.status.state == "running":
            self.status.state, self.status.message = "cancelled", self._cancelled_message()
        return self.status

    def _cancelled_message(self) -> str:
        return "cancelled"

    def wait(self, poll_seconds: float = 0.5, on_status=None) -> BakeStatus:
        while self.poll().state == "running":
            if on_status is not None:
                on_status(self.status)
            time.sleep(poll_seconds)
        return self.status


@dataclass(kw_only=True)
class BakeJob(ChildSteps):
    """Export, train, ONNX: progress from the dataset manifest and the trainer's log.jsonl."""

    dataset: Path
    run: Path

    def _progress(self, step: Step) -> None:
        if step.phase == "export":
            self.status.done, self.status.total = _export_done(self.dataset)
        elif step.phase == "train":
            record = run_folder.last_train_record(self.run)
            if record is not None:
                self.status.done, self.status.loss = int(record["step"]), float(record["loss"])

    def _finished(self) -> tuple[str, str]:
        return "done", f"bake finished: {self.run} ({self.phases_line()})"

    def _cancelled_message(self) -> str:
        return "bake cancelled; Bake again to resume"


def plan_bake(blend: str, dataset: str, run: str, export_args: list[str], train_args: list[str],
              trainer_python: str, blender_binary: str | None = None) -> BakeJob:
    """Check the trainer interpreter first, then lay out the two child processes."""
    problem = torch_problem(trainer_python)
    if problem:
        raise SsnrbError(problem)
    dataset_path, run_path = Path(dataset).resolve(), Path(run).resolve()
    logs = run_path / "logs"
    steps = [Step("export", export_command(blend, str(dataset_path), export_args, blender_binary),
                  logs / "export.log", environment=None if blender_binary else blender_side_environment()),
             Step("train", train_command(trainer_python, str(dataset_path), str(run_path), train_args),
                  logs / "train.log", total=_steps_in(train_args)),
             # a step of its own, not the end of `train`: it also runs when a resumed train has nothing left
             # to do, a failure names its own phase and log, and `ssnrb onnx` re-exports any run alone
             Step("onnx", onnx_command(trainer_python, str(run_path)), logs / "onnx.log")]
    return BakeJob(dataset=dataset_path, run=run_path, steps=steps, logs_dir=logs)


def _steps_in(train_args: list[str]) -> int | None:
    if "--steps" in train_args:
        return int(train_args[train_args.index("--steps") + 1])
    return None
