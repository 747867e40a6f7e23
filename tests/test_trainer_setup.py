"""Set up trainer: a real venv and pip install in child processes, pins as in the lock, offline said plainly."""

import subprocess
import sys
from pathlib import Path

from ssnrb.ssnrb_addon import bake_job
from ssnrb.ssnrb_addon.trainer_setup import plan_trainer_setup, venv_python

ROOT = Path(__file__).resolve().parents[1]


def _locked_versions():
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if "==" in line and not line.startswith("#"):
            name, version = line.split(";")[0].strip().split("==")
            pins[name.lower().replace("_", "-")] = version
    return pins


def test_the_trainer_pins_are_the_lock_versions():
    locked = _locked_versions()
    for requirement in bake_job.TRAINER_REQUIREMENTS:
        name, version = requirement.split("==")
        assert locked.get(name.lower()) == version, f"{requirement} differs from requirements.lock"
    # what torch_problem checks is what the setup installs
    installed_names = {r.split("==")[0].lower() for r in bake_job.TRAINER_REQUIREMENTS}
    assert {m.lower() for m in bake_job.TRAINER_MODULES} <= installed_names


def test_setup_makes_a_venv_that_imports_what_it_installed(tmp_path):
    """A small real install (tqdm, pinned) through the same children and checks as the full one."""
    job = plan_trainer_setup(tmp_path / "trainer" / "venv", requirements=("tqdm==4.70.1",), modules=("tqdm",))
    assert [step.phase for step in job.steps] == ["venv", "install"]
    job.start()
    seen = []
    status = job.wait(poll_seconds=0.1, on_status=lambda s: seen.append((s.phase, s.done, s.total)))
    assert status.state == "done", status.message
    python = venv_python(tmp_path / "trainer" / "venv")
    assert status.message == f"trainer ready: {python}"
    assert ("install", 0, 1) in seen or any(phase.startswith("install") for phase, _, _ in seen)
    assert (job.status.done, job.status.total) == (1, 1)
    version = subprocess.run([str(python), "-c", "import tqdm, sys; print(tqdm.__version__, sys.prefix)"],
                             capture_output=True, text=True)
    assert version.stdout.split() == ["4.70.1", str(tmp_path / "trainer" / "venv")]
    # the new venv sees none of this venv's packages (no PYTHONPATH leaks into it)
    assert subprocess.run([str(python), "-c", "import numpy"], capture_output=True).returncode != 0
    # a second setup reuses the venv: only the install step, nothing left to do
    again = plan_trainer_setup(tmp_path / "trainer" / "venv", requirements=("tqdm==4.70.1",), modules=("tqdm",))
    assert [step.phase for step in again.steps] == ["install"]
    again.start()
    assert again.wait(poll_seconds=0.1).state == "done"


def test_offline_setup_says_so_and_names_its_log(tmp_path, monkeypatch):
    for key, value in {"PIP_CONFIG_FILE": "/dev/null", "PIP_INDEX_URL": "http://127.0.0.1:9/simple",
                       "PIP_FIND_LINKS": "", "PIP_EXTRA_INDEX_URL": "", "PIP_RETRIES": "0", "PIP_TIMEOUT": "1",
                       "PIP_NO_CACHE_DIR": "1"}.items():
        monkeypatch.setenv(key, value)
    job = plan_trainer_setup(tmp_path / "venv", requirements=("tqdm==4.70.1",), modules=("tqdm",),
                             base_python=sys.executable)
    job.start()
    status = job.wait(poll_seconds=0.1)
    assert status.state == "failed"
    assert status.message.startswith("the package index could not be reached (offline?)")
    assert str(tmp_path / "trainer-setup.log") in status.message
