"""``ssnrb lock``: the hashes of every file SSNRB installs from the package index, regenerated in one command.

Two generated files, both from requirements.lock's versions and the index's own files:
- wheel_hashes.toml: the sha256 of each wheel blender_manifest.toml bundles (``ssnrb package``
  refuses a download whose bytes differ); the manifest's wheel names follow the lock's versions.
- ssnrb_addon/trainer_lock.toml: for each platform the manifest names, every file Set up trainer
  installs (the trainer's pins and all they pull in), with its sha256 and size, for
  ``pip install --require-hashes``.
The index is PyPI, the one an artist's pip uses, whatever this machine's pip is configured with.
Repository tooling: neither bpy nor torch.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import tomllib
import urllib.request
from pathlib import Path

from .errors import SsnrbError
from .extension_zip import manifest_platforms, manifest_wheels, sha256_of

ROOT = Path(__file__).resolve().parent
INDEX_URL = "https://pypi.org/simple"
WHEEL_HASHES = "wheel_hashes.toml"
TRAINER_LOCK = Path("ssnrb_addon") / "trainer_lock.toml"
LOCK_PYTHON = "3.11"  # Blender 4.5 LTS and 5.0 both ship Python 3.11


def pip_platform_tags(platform: str) -> list[str]:
    """pip's ``--platform`` values for one of the manifest's platforms: pip does not widen a tag to the
    older ones it implies, so every tag Blender's minimum OS accepts is named (glibc 2.28 for Blender
    on Linux; macOS 11 to 14, torch 2.13's own floor on arm64)."""
    if platform == "linux-x64":
        return ([f"manylinux_2_{minor}_x86_64" for minor in range(28, 4, -1)]
                + ["manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"])
    if platform == "windows-x64":
        return ["win_amd64"]
    if platform == "macos-arm64":
        return ([f"macosx_{major}_0_{arch}" for major in range(14, 10, -1) for arch in ("arm64", "universal2")]
                + [f"macosx_10_{minor}_universal2" for minor in range(16, 8, -1)])
    raise SsnrbError(f"no pip platform tags for {platform!r}: add them to package_locks.pip_platform_tags")


def _platform_of_wheel_tag(tag: str) -> str:
    if tag == "any":
        return "any"
    if "manylinux" in tag and tag.endswith("x86_64"):
        return "linux-x64"
    if tag == "win_amd64":
        return "windows-x64"
    if tag.startswith("macosx") and tag.endswith(("arm64", "universal2")):
        return "macos-arm64"
    raise SsnrbError(f"wheel platform tag {tag!r} belongs to no platform in blender_manifest.toml")


def index_environment() -> dict:
    """This process's environment with pip's own configuration switched off (its local mirrors,
    find-links and constraints), so pip sees only INDEX_URL; certificates and proxies stay."""
    environment = {key: value for key, value in os.environ.items()
                   if not key.startswith("PIP_") or key in ("PIP_CERT", "PIP_DEFAULT_TIMEOUT", "PIP_PROXY")}
    environment["PIP_CONFIG_FILE"] = os.devnull
    return environment


# The environment markers of each platform (PEP 508) under Blender's Python: pip evaluates a
# dependency's markers against the machine it runs on even with --platform, so a resolution for
# Windows on Linux would pull torch's Linux-only CUDA packages. _pip runs pip with these instead.
MARKER_ENVIRONMENTS = {
    "linux-x64": {"os_name": "posix", "sys_platform": "linux", "platform_system": "Linux",
                  "platform_machine": "x86_64"},
    "windows-x64": {"os_name": "nt", "sys_platform": "win32", "platform_system": "Windows",
                    "platform_machine": "AMD64"},
    "macos-arm64": {"os_name": "posix", "sys_platform": "darwin", "platform_system": "Darwin",
                    "platform_machine": "arm64"},
}
_PIP_WITH_MARKERS = """
import json, runpy, sys
from pip._vendor.packaging import markers
target = json.loads(sys.argv.pop(1))
native = markers.default_environment
markers.default_environment = lambda: {**native(), **target}
sys.argv[0] = "pip"
runpy.run_module("pip", run_name="__main__", alter_sys=True)
"""


def _marker_environment(platform: str) -> dict:
    full = LOCK_PYTHON + ".9"
    return {**MARKER_ENVIRONMENTS[platform], "python_version": LOCK_PYTHON, "python_full_version": full,
            "implementation_name": "cpython", "implementation_version": full,
            "platform_python_implementation": "CPython", "platform_release": "", "platform_version": ""}


def _pip(*arguments: str, platform: str | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "pip"]
    if platform is not None:
        command = [sys.executable, "-c", _PIP_WITH_MARKERS, json.dumps(_marker_environment(platform))]
    result = subprocess.run([*command, "--disable-pip-version-check", *arguments],
                            capture_output=True, text=True, env=index_environment())
    if result.returncode != 0:
        detail = (result.stderr.strip().splitlines() or ["no output"])[-1]
        raise SsnrbError(f"pip {arguments[0]} against {INDEX_URL} failed ({detail}); the lock files are unchanged")
    return result


def index_files(name: str) -> dict[str, dict]:
    """{file name: {sha256, size}} of one project, from the index's JSON API (PEP 691, sizes PEP 700)."""
    request = urllib.request.Request(f"{INDEX_URL}/{name.lower()}/",
                                     headers={"Accept": "application/vnd.pypi.simple.v1+json"})
    with urllib.request.urlopen(request, timeout=60) as response:
        files = json.load(response)["files"]
    return {entry["filename"]: {"sha256": entry["hashes"].get("sha256"), "size": entry.get("size")}
            for entry in files}


def locked_versions(root: Path = ROOT) -> dict[str, str]:
    """requirements.lock as {normalised name: version}."""
    pins = {}
    for line in (Path(root) / "requirements.lock").read_text().splitlines():
        if "==" in line and not line.lstrip().startswith("#"):
            name, version = line.split(";")[0].strip().split("==")
            pins[normalised(name)] = version
    return pins


def normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _write_atomically(path: Path, text: str) -> None:
    scratch = path.with_name(f".{path.name}.tmp")
    scratch.write_text(text)
    os.replace(scratch, path)


# --- bundled wheels ---------------------------------------------------------------------------------------

def _download_wheel(name: str, version: str, platform_tag: str, python_tag: str, abi: str, dest: Path) -> Path:
    platform = _platform_of_wheel_tag(platform_tag)
    arguments = ["download", "--quiet", "--no-deps", "--only-binary=:all:", "--index-url", INDEX_URL,
                 "--dest", str(dest), f"{name}=={version}"]
    for tag in (["any"] if platform == "any" else pip_platform_tags(platform)):
        arguments += ["--platform", tag]
    if python_tag.startswith("cp"):
        arguments += ["--python-version", LOCK_PYTHON, "--implementation", "cp", "--abi", abi]
    _pip(*arguments)
    got = sorted(dest.glob("*.whl"))
    if len(got) != 1:
        raise SsnrbError(f"pip download {name}=={version} ({platform}) gave {len(got)} wheels, expected one")
    return got[0]


def bundled_wheel_hashes(root: Path = ROOT, log=print) -> dict[str, dict]:
    """Download each bundled wheel at requirements.lock's version from the index, check its bytes
    against the hash the index publishes and move it into wheels/. -> {file name: {name, version, sha256}}."""
    root = Path(root)
    versions = locked_versions(root)
    (root / "wheels").mkdir(exist_ok=True)
    locked: dict[str, dict] = {}
    for relative in manifest_wheels(root):
        name, _, python_tag, abi, platform_tag = Path(relative).name[:-len(".whl")].split("-")
        version = versions.get(normalised(name))
        if version is None:
            raise SsnrbError(f"blender_manifest.toml bundles {name}, which requirements.lock does not pin")
        with tempfile.TemporaryDirectory(dir=root / "wheels", prefix=".lock-") as scratch:
            wheel = _download_wheel(name, version, platform_tag, python_tag, abi, Path(scratch))
            digest = sha256_of(wheel)
            published = index_files(name).get(wheel.name, {}).get("sha256")
            if published != digest:
                raise SsnrbError(f"{wheel.name}: the download's sha256 {digest} differs from the {published} "
                                 f"{INDEX_URL} publishes; the lock files are unchanged")
            os.replace(wheel, root / "wheels" / wheel.name)
        locked[wheel.name] = {"name": name, "version": version, "sha256": digest}
        log(f"[ssnrb] {wheel.name} sha256 {digest}")
    return locked


def write_wheel_hashes(root: Path, locked: dict[str, dict]) -> None:
    """wheel_hashes.toml, and the manifest's wheel list renamed to the files locked."""
    _write_manifest_wheels(Path(root), list(locked))
    lines = ["# The sha256 of every wheel blender_manifest.toml bundles, as the package index serves it;",
             "# `ssnrb package` refuses a wheel whose bytes differ. Generated: after a version change in",
             "# requirements.lock, run ./run ssnrb lock (it rewrites this file and the manifest's wheels).", ""]
    for file_name, entry in locked.items():
        lines.append(f'"{file_name}" = {{ name = "{entry["name"]}", version = "{entry["version"]}", '
                     f'sha256 = "{entry["sha256"]}" }}')
    _write_atomically(Path(root) / WHEEL_HASHES, "\n".join(lines) + "\n")


def _write_manifest_wheels(root: Path, file_names: list[str]) -> None:
    path = root / "blender_manifest.toml"
    text = path.read_text()
    block = "wheels = [\n" + "".join(f'  "./wheels/{name}",\n' for name in file_names) + "]"
    updated, count = re.subn(r"^wheels = \[\n(?:[^\]]*\n)?\]", block, text, flags=re.M)
    if count != 1:
        raise SsnrbError(f"{path}: found no `wheels = [...]` list to rewrite")
    if updated != text:
        _write_atomically(path, updated)


# --- the trainer ------------------------------------------------------------------------------------------

def resolve_for_platform(requirements: list[str], platform: str, constraints: Path | None = None) -> list[dict]:
    """Every file pip would install for ``requirements`` on ``platform`` under Blender's Python, from a
    dry run against the index: [{name, version, file, sha256}] (wheels only, the index's own hashes)."""
    with tempfile.TemporaryDirectory(prefix="ssnrb-lock-") as scratch:
        report = Path(scratch) / "report.json"
        arguments = ["install", "--dry-run", "--quiet", "--ignore-installed", "--report", str(report),
                     "--target", str(Path(scratch) / "target"), "--only-binary=:all:", "--index-url", INDEX_URL,
                     "--python-version", LOCK_PYTHON, "--implementation", "cp",
                     "--abi", "cp" + LOCK_PYTHON.replace(".", ""), "--abi", "abi3", "--abi", "none"]
        for tag in pip_platform_tags(platform):
            arguments += ["--platform", tag]
        if constraints is not None:
            arguments += ["--constraint", str(constraints)]
        _pip(*arguments, *requirements, platform=platform)
        installs = json.loads(report.read_text())["install"]
    files = []
    for item in installs:
        url = item["download_info"]["url"]
        digest = item["download_info"].get("archive_info", {}).get("hashes", {}).get("sha256")
        if digest is None:
            raise SsnrbError(f"the index gave no sha256 for {url}; it cannot be locked")
        files.append({"name": item["metadata"]["name"], "version": item["metadata"]["version"],
                      "file": url.rsplit("/", 1)[-1].split("#")[0], "sha256": digest})
    return sorted(files, key=lambda entry: normalised(entry["name"]))


def trainer_files(root: Path = ROOT, log=print) -> dict[str, list[dict]]:
    """Per platform, each file Set up trainer installs, with the sizes the index reports.
    Transitive packages that requirements.lock also pins keep its versions."""
    from .ssnrb_addon.bake_job import TRAINER_REQUIREMENTS

    root = Path(root)
    platforms: dict[str, list[dict]] = {}
    sizes: dict[str, dict[str, dict]] = {}
    for platform in manifest_platforms(root):
        files = resolve_for_platform(list(TRAINER_REQUIREMENTS), platform, constraints=root / "requirements.lock")
        for entry in files:
            key = normalised(entry["name"])
            if key not in sizes:
                sizes[key] = index_files(entry["name"])
            entry["size"] = sizes[key].get(entry["file"], {}).get("size")
        platforms[platform] = files
        total = sum(entry["size"] or 0 for entry in files)
        log(f"[ssnrb] trainer on {platform}: {len(files)} files, {total / 1e9:.2f} GB")
    return platforms


def write_trainer_lock(root: Path, platforms: dict[str, list[dict]]) -> None:
    from .ssnrb_addon.bake_job import TRAINER_REQUIREMENTS

    lines = ["# Set up trainer's files, per platform: every package pip installs for the trainer's pins",
             "# (ssnrb_addon/bake_job.TRAINER_REQUIREMENTS) under Blender's Python, with the sha256 and size",
             "# the package index reports, for `pip install --require-hashes`. Generated by ./run ssnrb lock.", "",
             f'index = "{INDEX_URL}"', f'python = "{LOCK_PYTHON}"',
             "requirements = [" + ", ".join(f'"{r}"' for r in TRAINER_REQUIREMENTS) + "]"]
    for platform, files in platforms.items():
        for entry in files:
            lines += ["", f'[[platforms."{platform}"]]', f'name = "{entry["name"]}"',
                      f'version = "{entry["version"]}"', f'file = "{entry["file"]}"',
                      f'sha256 = "{entry["sha256"]}"', f"size = {entry['size'] if entry['size'] is not None else -1}"]
    _write_atomically(root / TRAINER_LOCK, "\n".join(lines) + "\n")


def lock_everything(root: Path = ROOT, log=print) -> None:
    """Both locks from the index; nothing is written until both resolved."""
    wheels = bundled_wheel_hashes(root, log=log)
    trainer = trainer_files(root, log=log)
    write_wheel_hashes(root, wheels)
    write_trainer_lock(root, trainer)
    log(f"[ssnrb] wrote {WHEEL_HASHES}, {TRAINER_LOCK} and blender_manifest.toml's wheels")


def read_toml(path: Path) -> dict:
    with open(path, "rb") as handle:
        return tomllib.load(handle)
