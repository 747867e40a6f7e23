"""`ssnrb lock`: hashes regenerated from the package index when a version changes, markers read per platform."""

import shutil
import tomllib
from pathlib import Path

from ssnrb.extension_zip import manifest_wheels, sha256_of, wheel_hashes
from ssnrb.package_locks import bundled_wheel_hashes, index_files, resolve_for_platform, write_wheel_hashes

ROOT = Path(__file__).resolve().parents[1]


def test_a_version_change_in_the_lock_renames_the_manifest_wheel_and_records_its_hash(tmp_path):
    root = tmp_path / "source"
    root.mkdir()
    shutil.copy(ROOT / "blender_manifest.toml", root)
    manifest = (root / "blender_manifest.toml").read_text()
    start, end = manifest.index("wheels = ["), manifest.index("]", manifest.index("wheels = ["))
    (root / "blender_manifest.toml").write_text(
        manifest[:start] + 'wheels = [\n  "./wheels/tqdm-4.70.1-py3-none-any.whl",\n' + manifest[end:])
    (root / "requirements.lock").write_text("tqdm==4.70.2\n")  # the version change
    locked = bundled_wheel_hashes(root, log=lambda line: None)
    write_wheel_hashes(root, locked)
    assert manifest_wheels(root) == ["./wheels/tqdm-4.70.2-py3-none-any.whl"]
    assert tomllib.loads((root / "blender_manifest.toml").read_text())["platforms"]  # the rest kept
    entry = wheel_hashes(root)["tqdm-4.70.2-py3-none-any.whl"]
    assert entry["version"] == "4.70.2"
    assert entry["sha256"] == sha256_of(root / "wheels" / "tqdm-4.70.2-py3-none-any.whl")
    assert entry["sha256"] == index_files("tqdm")["tqdm-4.70.2-py3-none-any.whl"]["sha256"]
    assert entry["sha256"] != wheel_hashes()["tqdm-4.70.1-py3-none-any.whl"]["sha256"]


def test_each_platform_is_resolved_with_its_own_markers():
    """tqdm needs colorama on Windows only (`platform_system == "Windows"`); pip alone, run on Linux, would
    read the marker against this machine whatever --platform says."""
    windows = resolve_for_platform(["tqdm==4.70.1"], "windows-x64")
    linux = resolve_for_platform(["tqdm==4.70.1"], "linux-x64")
    assert sorted(entry["name"] for entry in windows) == ["colorama", "tqdm"]
    assert [entry["name"] for entry in linux] == ["tqdm"]
    assert linux[0]["sha256"] == wheel_hashes()["tqdm-4.70.1-py3-none-any.whl"]["sha256"]
