"""Build the extension zip with Blender's own packager (``blender -c extension build``).

There is no blender binary in the bpy module, but the packager is a stand-alone script
shipped inside bpy, so we run it with this interpreter; it honours the manifest's
``[build] paths_exclude_pattern`` (tests, CI, benchmarks and caches stay out).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from .errors import SsnrbError

ROOT = Path(__file__).resolve().parent


def blender_ext_script() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SsnrbError("building the extension needs the bpy module (run through ./run, which installs bpy==5.0.1)")
    bpy_dir = Path(next(iter(spec.submodule_search_locations)))
    candidates = sorted(bpy_dir.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not candidates:
        raise SsnrbError(f"Blender's extension packager (bl_pkg/cli/blender_ext.py) was not found under {bpy_dir}")
    return candidates[-1]


def _run_packager(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(blender_ext_script()), *args], capture_output=True, text=True)


def validate(path: os.PathLike | str) -> None:
    result = _run_packager("validate", str(path))
    if result.returncode != 0:
        raise SsnrbError(f"extension manifest in {path} is invalid:\n{result.stdout}{result.stderr}")


def build_extension_zip(out_dir: os.PathLike | str = "dist") -> Path:
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    validate(ROOT)
    result = _run_packager("build", "--source-dir", str(ROOT), "--output-dir", str(out))
    if result.returncode != 0:
        raise SsnrbError(f"building the extension failed:\n{result.stdout}{result.stderr}")
    from . import __version__

    zip_path = out / f"ssnrb-{__version__}.zip"
    if not zip_path.is_file():
        raise SsnrbError(f"the packager reported success but {zip_path} is missing:\n{result.stdout}")
    return zip_path
