"""Set up trainer: a venv in the extension's user data with the pinned trainer packages.

Blender's Python has no torch and the zip does not carry it (several hundred MB per
platform), so the Bake trains in a separate interpreter. This makes one: ``python -m venv``
with Blender's own Python, then ``pip install`` of bake_job.TRAINER_REQUIREMENTS, as child
processes (Blender stays responsive), with progress read from pip's log. No bpy here: the
preferences' Set up trainer button (operators/trainer_setup.py) and the tests drive it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from .bake_job import TRAINER_MODULES, TRAINER_REQUIREMENTS, BakeStatus, ChildSteps, Step

LOG_NAME = "trainer-setup.log"

# The setup in progress, under the key "setup" (one per Blender session): the operator's modal
# and the preferences' progress line both read it.
RUNNING: dict[str, "TrainerSetup"] = {}

# What pip prints when the package index cannot be reached (or holds nothing for this machine)
OFFLINE_SIGNS = ("NewConnectionError", "Temporary failure in name resolution", "Name or service not known",
                 "Network is unreachable", "Connection refused", "ConnectTimeout", "ReadTimeout", "ProxyError",
                 "No matching distribution found", "Could not find a version that satisfies")


def venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")


def _requirement_name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


@dataclass(kw_only=True)
class TrainerSetup(ChildSteps):
    """The two children (venv, pip install) and the check that the trainer modules import."""

    venv: Path
    requirements: tuple[str, ...] = TRAINER_REQUIREMENTS
    modules: tuple[str, ...] = TRAINER_MODULES

    def _progress(self, step: Step) -> None:
        if not step.phase.startswith("install"):
            return
        wanted = {_requirement_name(r) for r in self.requirements}
        log = _log_text(step.log_path)
        # "Collecting NAME..." from an index, "Processing /path/NAME-VERSION-....whl" from a local file
        names = re.findall(r"^Collecting ([A-Za-z0-9_.\-]+)", log, re.M)
        names += re.findall(r"^Processing \S*?([A-Za-z0-9_.]+)-\d[^/\s]*\.whl", log, re.M)
        collected = {name.lower().replace("_", "-") for name in names}
        self.status.done, self.status.total = len(collected & wanted), len(wanted)
        if "Installing collected packages" in log:
            self.status.phase = "install (unpacking)"

    def _finished(self) -> tuple[str, str]:
        python = venv_python(self.venv)
        check = subprocess.run([str(python), "-c", "import " + ", ".join(self.modules)], capture_output=True,
                               text=True, stdin=subprocess.DEVNULL, env=clean_environment())
        if check.returncode != 0:
            detail = (check.stderr.strip().splitlines() or [""])[-1]
            return "failed", f"the new trainer Python {python} cannot import {', '.join(self.modules)} ({detail})"
        return "done", f"trainer ready: {python}"

    def _failure_message(self, step: Step, code: int) -> str:
        log = _log_text(step.log_path)
        if step.phase.startswith("install") and any(sign in log for sign in OFFLINE_SIGNS):
            return (f"the package index could not be reached (offline?), so the trainer packages were not "
                    f"installed; connect to the internet and press Set up trainer again, or set Trainer Python "
                    f"to an interpreter that has {', '.join(self.modules)}; log: {step.log_path}")
        return super()._failure_message(step, code)

    def _cancelled_message(self) -> str:
        return "trainer setup cancelled; press Set up trainer again to finish it"


def clean_environment() -> dict:
    """The environment without what would make the new venv see another Python's packages
    (the extension's PYTHONPATH, an active virtualenv, Blender's PYTHONHOME)."""
    return {key: value for key, value in os.environ.items()
            if key not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONUSERBASE", "PIP_USER")}


def _log_text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def plan_trainer_setup(venv: Path | str, requirements: tuple[str, ...] = TRAINER_REQUIREMENTS,
                       modules: tuple[str, ...] = TRAINER_MODULES, base_python: str | None = None) -> TrainerSetup:
    """The children that make ``venv`` a trainer Python; an existing venv is reused (pip then
    installs only what is missing), so a cancelled or failed setup resumes."""
    venv = Path(venv).resolve()
    venv.parent.mkdir(parents=True, exist_ok=True)
    logs = venv.parent
    log_path = logs / LOG_NAME
    steps = []
    if not venv_python(venv).is_file():
        steps.append(Step("venv", [base_python or sys.executable, "-m", "venv", str(venv)], log_path,
                          environment=clean_environment()))
    steps.append(Step("install", [str(venv_python(venv)), "-m", "pip", "install", "--progress-bar", "off",
                                  "--disable-pip-version-check", *requirements], log_path, total=len(requirements),
                      environment=clean_environment()))
    return TrainerSetup(steps=steps, logs_dir=logs, venv=venv, requirements=tuple(requirements), modules=modules,
                        status=BakeStatus())
