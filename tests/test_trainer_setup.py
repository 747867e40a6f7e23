"""Set up trainer: a real venv, a plan shown before any download, a hash-checked pip install, offline said plainly."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

from ssnrb.ssnrb_addon import bake_job
from ssnrb.ssnrb_addon.trainer_setup import (LOCK_PATH, LockedFile, locked_files, plan_trainer_download,
                                             plan_trainer_install, venv_python)

ROOT = Path(__file__).resolve().parents[1]
LOCK = tomllib.loads(LOCK_PATH.read_text())


def _locked_versions():
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if "==" in line and not line.startswith("#"):
            name, version = line.split(";")[0].strip().split("==")
            pins[name.lower().replace("_", "-")] = version
    return pins


def _tqdm():
    return tuple(entry for entry in locked_files() if entry.name == "tqdm")


def test_the_trainer_pins_are_the_lock_versions():
    locked = _locked_versions()
    for requirement in bake_job.TRAINER_REQUIREMENTS:
        name, version = requirement.split("==")
        assert locked.get(name.lower()) == version, f"{requirement} differs from requirements.lock"
    # what torch_problem checks is what the setup installs
    installed_names = {r.split("==")[0].lower() for r in bake_job.TRAINER_REQUIREMENTS}
    assert {m.lower() for m in bake_job.TRAINER_MODULES} <= installed_names


def test_the_trainer_lock_holds_every_pin_for_every_platform_with_one_hash_per_file():
    """trainer_lock.toml (`ssnrb lock`) against bake_job's pins, requirements.lock and the manifest's platforms."""
    assert tuple(LOCK["requirements"]) == bake_job.TRAINER_REQUIREMENTS
    assert LOCK["python"] == "3.11"
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert sorted(LOCK["platforms"]) == sorted(manifest["platforms"])
    dev_pins = _locked_versions()
    for platform, entries in LOCK["platforms"].items():
        by_name = {entry["name"].lower().replace("_", "-"): entry for entry in entries}
        assert len(by_name) == len(entries), platform
        for requirement in bake_job.TRAINER_REQUIREMENTS:
            name, version = requirement.lower().split("==")
            assert by_name[name]["version"] == version, (platform, requirement)
        for name, entry in by_name.items():
            assert re.fullmatch(r"[0-9a-f]{64}", entry["sha256"]), (platform, name)
            assert entry["file"].endswith(".whl") and entry["size"] > 0, (platform, name)
            file_name, file_version = entry["file"].split("-")[:2]
            assert (file_name.lower().replace("_", "-"), file_version) == (name.replace(".", "-"), entry["version"])
            if name in dev_pins:  # a package the tested environment also has is at its version
                assert entry["version"] == dev_pins[name], (platform, name)
    # torch's CUDA libraries come with it on Linux only: the markers were read for each platform
    assert any(name.startswith("nvidia") for name in (e["name"] for e in LOCK["platforms"]["linux-x64"]))
    assert not any(e["name"].startswith("nvidia") for e in LOCK["platforms"]["windows-x64"])


def test_no_lock_for_another_platform_or_python():
    assert locked_files(platform="linux-arm64") is None
    assert locked_files(python=(3, 13)) is None
    assert len(locked_files(platform="windows-x64", python=(3, 11))) == len(LOCK["platforms"]["windows-x64"])


def test_plan_shows_the_download_then_the_install_is_hash_checked(tmp_path):
    """The lock's own tqdm file, planned (size as the index reports it, nothing installed), then installed."""
    venv = tmp_path / "trainer" / "venv"
    planning = plan_trainer_download(venv, files=_tqdm(), base_python=sys.executable)
    assert [step.phase for step in planning.steps] == ["venv", "plan", "plan (sizes)"]
    assert "--require-hashes" in planning.steps[1].command
    planning.start()
    status = planning.wait(poll_seconds=0.1)
    assert status.state == "done", status.message
    plan = planning.plan
    assert [(f.name, f.version, f.file) for f in plan.files] == [("tqdm", "4.70.1", "tqdm-4.70.1-py3-none-any.whl")]
    assert plan.files[0].size == _tqdm()[0].size == 80199  # what the index serves is what the lock recorded
    assert plan.hash_checked and status.message == plan.headline()
    assert plan.largest() == ["tqdm 4.70.1: 80.2 kB"]
    python = venv_python(venv)
    assert subprocess.run([str(python), "-c", "import tqdm"], capture_output=True).returncode != 0  # not yet
    job = plan_trainer_install(plan, modules=("tqdm",))
    assert "--require-hashes" in job.steps[0].command
    job.start()
    seen = []
    status = job.wait(poll_seconds=0.1, on_status=lambda s: seen.append((s.phase, s.done, s.total)))
    assert status.state == "done", status.message
    assert status.message == f"trainer ready: {python}"
    assert (job.status.done, job.status.total) == (1, 1)
    version = subprocess.run([str(python), "-c", "import tqdm, sys; print(tqdm.__version__, sys.prefix)"],
                             capture_output=True, text=True)
    assert version.stdout.split() == ["4.70.1", str(venv)]
    # the new venv sees none of this venv's packages (no PYTHONPATH leaks into it)
    assert subprocess.run([str(python), "-c", "import numpy"], capture_output=True).returncode != 0
    # a second setup reuses the venv: no venv step, and nothing left to download
    again = plan_trainer_download(venv, files=_tqdm(), base_python=sys.executable)
    assert [step.phase for step in again.steps] == ["plan", "plan (sizes)"]
    again.start()
    assert again.wait(poll_seconds=0.1).state == "done"
    assert again.plan.files == [] and again.plan.headline().endswith("nothing to download")


def test_a_file_whose_hash_is_not_the_locks_is_refused_by_name(tmp_path):
    wrong = "1" * 64
    tampered = (LockedFile(**{**_tqdm()[0].__dict__, "sha256": wrong}),)
    planning = plan_trainer_download(tmp_path / "venv", files=tampered, base_python=sys.executable)
    planning.start()
    status = planning.wait(poll_seconds=0.1)
    assert status.state == "failed"
    assert status.message.startswith(f"tqdm-4.70.1-py3-none-any.whl (tqdm==4.70.1) has sha256 {_tqdm()[0].sha256}, "
                                     f"but the trainer lock records {wrong}: ")
    assert "nothing was installed" in status.message and str(tmp_path / "trainer-setup.log") in status.message


def test_without_a_lock_the_plan_says_it_is_not_hash_checked(tmp_path):
    planning = plan_trainer_download(tmp_path / "venv", files=None, requirements=("tqdm==4.70.1",),
                                     base_python=sys.executable)
    assert "--require-hashes" not in planning.steps[1].command
    planning.start()
    assert planning.wait(poll_seconds=0.1).state == "done"
    assert planning.plan.headline().endswith("; not hash-checked: no lock given")


def test_offline_setup_says_so_and_names_its_log(tmp_path, monkeypatch):
    for key, value in {"PIP_CONFIG_FILE": "/dev/null", "PIP_INDEX_URL": "http://127.0.0.1:9/simple",
                       "PIP_FIND_LINKS": "", "PIP_EXTRA_INDEX_URL": "", "PIP_RETRIES": "0", "PIP_TIMEOUT": "1",
                       "PIP_NO_CACHE_DIR": "1"}.items():
        monkeypatch.setenv(key, value)
    job = plan_trainer_download(tmp_path / "venv", files=_tqdm(), base_python=sys.executable)
    job.start()
    status = job.wait(poll_seconds=0.1)
    assert status.state == "failed"
    assert status.message.startswith("the package index could not be reached (offline?)")
    assert str(tmp_path / "trainer-setup.log") in status.message
