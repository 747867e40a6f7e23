"""Set up trainer: a venv in the extension's user data with the pinned trainer packages.

Blender's Python has no torch and the zip does not carry it (several hundred MB to a few GB
per platform), so the Bake trains in a separate interpreter. This makes one in two parts,
each a row of child processes (Blender stays responsive):
1. the plan: ``python -m venv`` with Blender's own Python, then a pip dry run of the trainer
   lock (trainer_lock.toml: every file for this platform, with its sha256) and the size of
   each file it would download, so the artist sees what and how much before saying yes;
2. the install: ``pip install --require-hashes`` of the same lock, progress read from pip's log.
Where the lock has no files for this platform or Python, the pins are installed without hashes
and the plan says so. No bpy here: the preferences (operators/trainer_setup.py) and the tests
drive it.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SsnrbError
from ..extension_zip import this_platform
from .bake_job import TRAINER_MODULES, TRAINER_REQUIREMENTS, BakeStatus, ChildSteps, Step

LOG_NAME = "trainer-setup.log"
LOCK_PATH = Path(__file__).with_name("trainer_lock.toml")
SIZES_SCRIPT = Path(__file__).with_name("download_sizes.py")

# The setup in progress, under the key "setup" (one per Blender session): the operator's modal
# and the preferences' progress line both read it.
RUNNING: dict[str, "TrainerSetup | TrainerPlanning"] = {}
# A finished plan the artist has not yet accepted or dismissed, under the key "setup".
PLANS: dict[str, "DownloadPlan"] = {}
# pip's words when a downloaded file's sha256 is not the lock's
HASH_MISMATCH_SIGNS = ("THESE PACKAGES DO NOT MATCH THE HASHES", "Hashes are required in --require-hashes mode")


@dataclass(frozen=True)
class LockedFile:
    name: str
    version: str
    file: str
    sha256: str
    size: int


def locked_files(platform: str | None = None, python: tuple[int, int] | None = None,
                 lock_path: Path = LOCK_PATH) -> tuple[LockedFile, ...] | None:
    """The lock's files for this platform under this Python, or None where it has none (another
    platform, or a Blender whose Python is not the lock's): that install cannot be hash-checked."""
    with open(lock_path, "rb") as handle:
        lock = tomllib.load(handle)
    python = python or sys.version_info[:2]
    if lock["python"] != f"{python[0]}.{python[1]}":
        return None
    entries = lock["platforms"].get(platform or this_platform())
    if not entries:
        return None
    return tuple(LockedFile(**entry) for entry in entries)


def requirement_lines(files: tuple[LockedFile, ...]) -> list[str]:
    """pip's hash-checking form: every file pinned, each with its one sha256."""
    return [f"{entry.name}=={entry.version} --hash=sha256:{entry.sha256}" for entry in files]


def format_bytes(count: int) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if count >= size:
            return f"{count / size:.{2 if unit == 'GB' else 1}f} {unit}"
    return f"{count} B"


@dataclass
class PlannedFile:
    name: str
    version: str
    file: str
    url: str
    size: int | None


@dataclass
class DownloadPlan:
    """What the install will fetch for this venv: files, sizes, and whether each is hash-checked."""

    venv: Path
    requirements_file: Path
    hash_checked: bool
    unchecked_reason: str = ""
    files: list[PlannedFile] = field(default_factory=list)

    @property
    def total_bytes(self) -> int:
        return sum(entry.size or 0 for entry in self.files)

    @property
    def unknown_sizes(self) -> int:
        return sum(entry.size is None for entry in self.files)

    @property
    def hosts(self) -> list[str]:
        from urllib.parse import urlparse

        return sorted({urlparse(entry.url).netloc or "this disk" for entry in self.files})

    def headline(self) -> str:
        if not self.files:
            return "the trainer's packages are all installed already: nothing to download"
        size = format_bytes(self.total_bytes) + (f" (+{self.unknown_sizes} of unknown size)"
                                                 if self.unknown_sizes else "")
        checked = ("each file checked against the sha256 in the add-on's trainer lock" if self.hash_checked
                   else f"not hash-checked: {self.unchecked_reason}")
        packages = f"{len(self.files)} package{'s' if len(self.files) != 1 else ''}"
        return (f"Set up trainer will download {packages}, {size}, from "
                f"{', '.join(self.hosts)}; {checked}")

    def largest(self, count: int = 6) -> list[str]:
        """The biggest downloads, one line each, then what the rest add up to."""
        ranked = sorted(self.files, key=lambda entry: -(entry.size or 0))
        lines = [f"{entry.name} {entry.version}: {format_bytes(entry.size) if entry.size is not None else 'size unknown'}"
                 for entry in ranked[:count]]
        rest = ranked[count:]
        if rest:
            lines.append(f"{len(rest)} more packages: {format_bytes(sum(entry.size or 0 for entry in rest))}")
        return lines

# What pip prints when the package index cannot be reached (or holds nothing for this machine)
OFFLINE_SIGNS = ("NewConnectionError", "Temporary failure in name resolution", "Name or service not known",
                 "Network is unreachable", "Connection refused", "ConnectTimeout", "ReadTimeout", "ProxyError",
                 "No matching distribution found", "Could not find a version that satisfies")


def venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")


def _requirement_name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


@dataclass(kw_only=True)
class TrainerChildren(ChildSteps):
    """What the plan and the install share: a failure said in the artist's terms (offline, a
    file whose hash is not the lock's), and a cancel that says how to resume."""

    venv: Path

    def _failure_message(self, step: Step, code: int) -> str:
        log = _log_text(step.log_path)
        if step.phase in ("plan", "install") and any(sign in log for sign in HASH_MISMATCH_SIGNS):
            return hash_mismatch_message(log, step.log_path)
        if step.phase in ("plan", "install") and any(sign in log for sign in OFFLINE_SIGNS):
            return (f"the package index could not be reached (offline?), so the trainer packages were not "
                    f"installed; connect to the internet and press Set up trainer again, or set Trainer Python "
                    f"to an interpreter that has {', '.join(TRAINER_MODULES)}; log: {step.log_path}")
        return super()._failure_message(step, code)

    def _cancelled_message(self) -> str:
        return "trainer setup cancelled; press Set up trainer again to finish it"


def hash_mismatch_message(log: str, log_path: Path) -> str:
    """pip's refusal of a file whose sha256 is not the lock's, with the file and both hashes."""
    found = re.search(r"^\s*(\S+) from (\S+).*?\n\s*Expected sha256 ([0-9a-f]+)\n\s*Got\s+([0-9a-f]+)", log, re.M)
    if found is None:
        what = "a downloaded file's sha256 is not the one the trainer lock records"
    else:
        requirement, url, expected, got = found.groups()
        what = (f"{url.split('#')[0].rsplit('/', 1)[-1]} ({requirement}) has sha256 {got}, but the trainer lock records "
                f"{expected}")
    return (f"{what}: the package index served other bytes than the lock was made from, so nothing was "
            f"installed; try again later or from another network, and report it if it persists; log: {log_path}")


@dataclass(kw_only=True)
class TrainerPlanning(TrainerChildren):
    """The venv, pip's dry run of the lock, and the download sizes: ends with ``plan``."""

    requirements_file: Path
    plan_path: Path
    hash_checked: bool
    unchecked_reason: str = ""
    plan: DownloadPlan | None = None

    def _finished(self) -> tuple[str, str]:
        files = json.loads(self.plan_path.read_text())["files"]
        self.plan = DownloadPlan(venv=self.venv, requirements_file=self.requirements_file,
                                 hash_checked=self.hash_checked, unchecked_reason=self.unchecked_reason,
                                 files=[PlannedFile(**entry) for entry in files])
        return "done", self.plan.headline()


@dataclass(kw_only=True)
class TrainerSetup(TrainerChildren):
    """The install of a plan's files, and the check that the trainer modules import."""

    requirements: tuple[str, ...] = ()  # names of the packages whose "Collecting" lines count as progress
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


_FROM_THE_LOCK = object()


def _python_version(python: str) -> tuple[int, int]:
    if python == sys.executable:
        return sys.version_info[:2]
    found = subprocess.run([python, "-c", "import sys; print(*sys.version_info[:2])"], capture_output=True,
                           text=True, env=clean_environment())
    if found.returncode != 0:
        raise SsnrbError(f"cannot run {python} to make the trainer's venv: {found.stderr.strip()}")
    major, minor = found.stdout.split()
    return int(major), int(minor)


def plan_trainer_download(venv: Path | str, files=_FROM_THE_LOCK, requirements: tuple[str, ...] = TRAINER_REQUIREMENTS,
                          base_python: str | None = None) -> TrainerPlanning:
    """The children that find what the install would download into ``venv`` and how big it is.

    ``files``: the hash-locked files to install (default: the trainer lock's for this platform and
    Python); None installs ``requirements`` unhashed. An existing venv is reused, so pip plans
    only what is missing and a cancelled or failed setup resumes."""
    venv = Path(venv).resolve()
    venv.parent.mkdir(parents=True, exist_ok=True)
    logs = venv.parent
    log_path = logs / LOG_NAME
    base = base_python or sys.executable
    if files is _FROM_THE_LOCK:
        version = _python_version(base)
        files = locked_files(python=version)
        reason = (f"the add-on's trainer lock has no files for {this_platform()} with Python "
                  f"{version[0]}.{version[1]}") if files is None else ""
    else:
        reason = "no lock given" if files is None else ""
    requirements_file = logs / "trainer-requirements.txt"
    lines = requirement_lines(files) if files is not None else list(requirements)
    scratch = requirements_file.with_name(requirements_file.name + ".tmp")
    scratch.write_text("\n".join(lines) + "\n")
    os.replace(scratch, requirements_file)
    report, plan = logs / "trainer-pip-report.json", logs / "trainer-plan.json"
    steps = []
    if not venv_python(venv).is_file():
        steps.append(Step("venv", [base, "-m", "venv", str(venv)], log_path, environment=clean_environment()))
    python = str(venv_python(venv))
    steps.append(Step("plan", [python, "-m", "pip", "install", "--dry-run", "--report", str(report),
                               "--progress-bar", "off", "--disable-pip-version-check",
                               *_hash_arguments(files is not None), "-r", str(requirements_file)],
                      log_path, environment=clean_environment()))
    steps.append(Step("plan (sizes)", [python, str(SIZES_SCRIPT), str(report), str(plan)], log_path,
                      environment=clean_environment()))
    return TrainerPlanning(steps=steps, logs_dir=logs, venv=venv, requirements_file=requirements_file,
                           plan_path=plan, hash_checked=files is not None, unchecked_reason=reason,
                           status=BakeStatus())


def _hash_arguments(hash_checked: bool) -> list[str]:
    # every file of the closure is in the lock, so pip need not resolve anything further
    return ["--require-hashes", "--no-deps"] if hash_checked else []


def plan_trainer_install(plan: DownloadPlan, modules: tuple[str, ...] = TRAINER_MODULES) -> TrainerSetup:
    """The child that installs exactly what ``plan`` showed the artist (its requirements file)."""
    log_path = plan.venv.parent / LOG_NAME
    python = str(venv_python(plan.venv))
    names = tuple(entry.name for entry in plan.files)
    step = Step("install", [python, "-m", "pip", "install", "--progress-bar", "off", "--disable-pip-version-check",
                            *_hash_arguments(plan.hash_checked), "-r", str(plan.requirements_file)],
                log_path, total=len(names), environment=clean_environment())
    return TrainerSetup(steps=[step], logs_dir=plan.venv.parent, venv=plan.venv, requirements=names,
                        modules=modules, status=BakeStatus())
