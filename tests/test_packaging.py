"""`pip install .` gives an `ssnrb` command: the package list is complete, versions agree, a fresh venv runs it."""

import os
import shutil
import subprocess
import sys
import tomllib

import pytest

from conftest import REPO
import ssnrb

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
NOT_SHIPPED = {"tests", "bench", ".venv", ".venv-blender45", "wheels", "build", "dist"}


def test_every_package_folder_is_listed():
    found = {"ssnrb"}
    for init in REPO.rglob("__init__.py"):
        parts = init.parent.relative_to(REPO).parts
        if parts and not (NOT_SHIPPED & set(parts)) and not any(p.startswith(".") for p in parts):
            found.add(".".join(("ssnrb",) + parts))
    assert set(PYPROJECT["tool"]["setuptools"]["packages"]) == found


def test_versions_agree():
    manifest = tomllib.loads((REPO / "blender_manifest.toml").read_text(encoding="utf-8"))
    assert PYPROJECT["project"]["version"] == ssnrb.__version__ == manifest["version"]
    assert PYPROJECT["project"]["scripts"]["ssnrb"] == "ssnrb.cli:console_main"


@pytest.mark.slow
def test_the_wheel_installs_the_ssnrb_command_in_a_fresh_venv(tmp_path):
    source = tmp_path / "source"
    tracked = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                             text=True, check=True).stdout.split()
    for name in tracked:  # a copy, so the build writes no build/ or egg-info into the checkout
        if (REPO / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, source / name)
    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                            "--wheel-dir", str(wheels), str(source)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-3000:]
    wheel = next(wheels.glob("ssnrb-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    installed = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install",
                                "--no-deps", "--no-index", "--quiet", str(wheel)],
                               capture_output=True, text=True, timeout=300)
    assert installed.returncode == 0, installed.stderr[-3000:]
    environment = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    shown = subprocess.run([str(venv / "bin" / "ssnrb"), "--help"], capture_output=True, text=True, timeout=60,
                           env=environment, cwd=tmp_path)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.startswith("usage: ssnrb ") and "train" in shown.stdout and "export" in shown.stdout
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import ssnrb, sys; print(ssnrb.__file__)"],
                           capture_output=True, text=True, env=environment, cwd=tmp_path)
    assert str(venv) in where.stdout  # the installed copy, not the checkout
