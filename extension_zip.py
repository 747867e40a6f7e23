"""Build the extension zips with Blender's own packager (``blender -c extension build``).

There is no blender binary in the bpy module, but the packager is a stand-alone script
shipped inside bpy, so we run it with this interpreter; it honours the manifest's
``[build] paths_exclude_pattern`` (tests, CI, benchmarks and caches stay out). The wheels
the manifest lists (what a stock Blender's Python lacks) are fetched from the package
index first and checked against wheel_hashes.toml, and ``--split-platforms`` gives one zip
per platform with only its wheels.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
import tempfile
import tomllib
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


def _manifest(root: os.PathLike | str = ROOT) -> dict:
    with open(Path(root) / "blender_manifest.toml", "rb") as handle:
        return tomllib.load(handle)


def manifest_platforms(root: os.PathLike | str = ROOT) -> list[str]:
    return list(_manifest(root)["platforms"])


def wheel_hashes(root: os.PathLike | str = ROOT) -> dict[str, dict]:
    """wheel_hashes.toml: {wheel file name: {name, version, sha256}} (written by ``ssnrb lock``)."""
    path = Path(root) / "wheel_hashes.toml"
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise SsnrbError(f"{path} is missing: run ./run ssnrb lock to record the bundled wheels' hashes")


def sha256_of(path: os.PathLike | str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_wheel(path: Path, expected: dict | None) -> None:
    """Refuse a wheel whose sha256 is not the one wheel_hashes.toml records for its name."""
    if expected is None:
        raise SsnrbError(f"{path.name} has no sha256 in wheel_hashes.toml: run ./run ssnrb lock after changing "
                         f"blender_manifest.toml's wheels")
    digest = sha256_of(path)
    if digest != expected["sha256"]:
        raise SsnrbError(f"{path} is not the wheel the lock names: its sha256 is {digest}, wheel_hashes.toml "
                         f"records {expected['sha256']}; delete the file and run `ssnrb package` again to "
                         f"download it afresh (if the version changed on purpose, run ./run ssnrb lock)")


def manifest_wheels(root: os.PathLike | str = ROOT) -> list[str]:
    """The manifest's ``wheels`` (paths relative to the extension root, e.g. ./wheels/x.whl)."""
    return list(_manifest(root).get("wheels", []))


def this_platform() -> str:
    """Blender's name for this machine's platform (linux-x64, windows-x64, macos-arm64, ...)."""
    system = {"darwin": "macos"}.get(platform.system().lower(), platform.system().lower())
    machine = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64"}.get(platform.machine().lower(),
                                                                        platform.machine().lower())
    return f"{system}-{machine}"


def _pip_download_arguments(filename: str) -> list[str]:
    """``pip download`` arguments that fetch exactly the wheel ``filename`` names, for any platform."""
    stem = filename[:-len(".whl")]
    parts = stem.split("-")
    if not filename.endswith(".whl") or len(parts) != 5:
        raise SsnrbError(f"blender_manifest.toml lists {filename!r}, which is not a wheel file name "
                         f"(name-version-python-abi-platform.whl)")
    name, version, python_tag, abi, platform_tag = parts
    arguments = ["--no-deps", "--only-binary=:all:", "--platform", platform_tag, f"{name}=={version}"]
    if python_tag.startswith("cp"):
        arguments += ["--python-version", python_tag[2:], "--implementation", "cp", "--abi", abi]
    return arguments


def download_wheels(root: os.PathLike | str = ROOT, log=print) -> list[Path]:
    """Fetch every wheel the manifest lists and ``root/wheels`` lacks from the package index, and
    check every one, fetched or already there, against wheel_hashes.toml.

    Each file arrives under a temporary name and is renamed into place only once its hash is
    right, so neither an interrupted download nor a swapped file ends up in wheels/; a file pip
    names differently from the manifest is an error (the manifest pins exact builds).
    -> the wheels fetched.
    """
    root = Path(root)
    hashes = wheel_hashes(root)
    fetched = []
    for relative in manifest_wheels(root):
        target = (root / relative).resolve()
        if target.is_file():
            check_wheel(target, hashes.get(target.name))
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        log(f"[ssnrb] downloading {target.name}")
        with tempfile.TemporaryDirectory(dir=target.parent, prefix=".download-") as scratch:
            result = subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
                                     "--dest", scratch, *_pip_download_arguments(target.name)],
                                    capture_output=True, text=True)
            got = Path(scratch) / target.name
            if result.returncode != 0 or not got.is_file():
                detail = (result.stderr.strip().splitlines() or ["pip found no such file"])[-1]
                raise SsnrbError(f"could not download {target.name} from the package index ({detail}); when "
                                 f"offline, copy the file into {target.parent} and run `ssnrb package` again")
            check_wheel(got, hashes.get(target.name))
            os.replace(got, target)
        fetched.append(target)
    return fetched


def build_extension_zips(out_dir: os.PathLike | str = "dist", log=print,
                         root: os.PathLike | str = ROOT) -> dict[str, Path]:
    """One zip per platform the manifest names (Blender's ``--split-platforms``), each holding
    only its platform's wheels, downloaded first where missing and hash-checked before any zip
    is built. -> {platform: zip path}."""
    root = Path(root)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    download_wheels(root, log=log)
    validate(root)
    result = _run_packager("build", "--source-dir", str(root), "--output-dir", str(out), "--split-platforms")
    if result.returncode != 0:
        raise SsnrbError(f"building the extension failed:\n{result.stdout}{result.stderr}")
    from . import __version__

    zips = {name: out / f"ssnrb-{__version__}-{name.replace('-', '_')}.zip" for name in manifest_platforms(root)}
    missing = [str(path) for path in zips.values() if not path.is_file()]
    if missing:
        raise SsnrbError(f"the packager reported success but {', '.join(missing)} is missing:\n{result.stdout}")
    return zips


def build_extension_zip(out_dir: os.PathLike | str = "dist", log=print) -> Path:
    """The zip for this machine's platform (all platforms' zips are built beside it)."""
    zips = build_extension_zips(out_dir, log=log)
    here = this_platform()
    if here not in zips:
        raise SsnrbError(f"blender_manifest.toml's platforms {sorted(zips)} do not include this machine ({here})")
    return zips[here]
