"""The wheels a stock Blender lacks: in the manifest at the lock's versions, one zip per platform with its own."""

import importlib.metadata
import shutil
import tomllib
import zipfile
from pathlib import Path

import pytest

from ssnrb.errors import SsnrbError
from ssnrb.extension_zip import (_pip_download_arguments, build_extension_zips, download_wheels, manifest_wheels,
                                 sha256_of, wheel_hashes)
from ssnrb.package_locks import _write_manifest_wheels

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
# what the Blender side imports that a stock Blender's Python does not have
BLENDER_SIDE_NEEDS = ("openexr", "onnxruntime", "tqdm")


def _wheel(path):
    name, version, python, abi, platform = Path(path).name[:-len(".whl")].split("-")
    return name.lower().replace("_", "-"), version, platform


def _locked():
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if "==" in line:
            name, version = line.split(";")[0].strip().split("==")
            pins[name.lower().replace("_", "-")] = version
    return pins


def test_every_wheel_is_at_the_lock_version():
    locked = _locked()
    for path in manifest_wheels():
        name, version, _ = _wheel(path)
        assert locked.get(name) == version, f"{Path(path).name}: requirements.lock pins {name}=={locked.get(name)}"


def test_every_platform_has_what_the_blender_side_imports_and_its_dependencies():
    wheels = [_wheel(path) for path in manifest_wheels()]
    pure = {name for name, _, platform in wheels if platform == "any"}
    # onnxruntime's own requirements (numpy is in every Blender)
    needed = {requirement.split(";")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
              for requirement in importlib.metadata.requires("onnxruntime") if "extra ==" not in requirement}
    assert needed - {"numpy"} <= pure
    for platform in MANIFEST["platforms"]:
        system, machine = platform.split("-")
        tag = {"linux": "linux", "windows": "win", "macos": "macosx"}[system]
        arch = {"x64": ("x86_64", "amd64"), "arm64": ("arm64", "aarch64")}[machine]
        for name in BLENDER_SIDE_NEEDS:
            assert any(n == name and (p == "any" or tag in p and p.endswith(arch)) for n, _, p in wheels), \
                (name, platform)


def test_pip_download_arguments_fetch_exactly_the_named_build():
    assert _pip_download_arguments("onnxruntime-1.31.1-cp311-cp311-win_amd64.whl") == [
        "--no-deps", "--only-binary=:all:", "--platform", "win_amd64", "onnxruntime==1.31.1",
        "--python-version", "311", "--implementation", "cp", "--abi", "cp311"]
    assert _pip_download_arguments("packaging-26.4-py3-none-any.whl") == [
        "--no-deps", "--only-binary=:all:", "--platform", "any", "packaging==26.4"]
    with pytest.raises(SsnrbError, match="not a wheel file name"):
        _pip_download_arguments("onnxruntime-1.31.1.tar.gz")


def test_each_platform_zip_holds_only_its_wheels(tmp_path):
    zips = build_extension_zips(tmp_path / "dist", log=lambda line: None)
    assert sorted(zips) == sorted(MANIFEST["platforms"])
    for platform, path in zips.items():
        archive = zipfile.ZipFile(path)
        held = sorted(Path(name).name for name in archive.namelist() if name.endswith(".whl"))
        # the packager records the split in the zip's manifest: [build.generated]
        shipped = tomllib.loads(archive.read("blender_manifest.toml").decode())["build"]["generated"]
        assert shipped["platforms"] == [platform]
        assert sorted(Path(w).name for w in shipped["wheels"]) == held
        assert {_wheel(w)[0] for w in held} >= set(BLENDER_SIDE_NEEDS) | {"flatbuffers", "protobuf", "packaging"}
        others = [w for w in held if _wheel(w)[2] != "any" and platform.split("-")[0] not in
                  _wheel(w)[2].replace("win", "windows").replace("macosx", "macos").replace("manylinux", "linux")]
        assert others == [], (platform, others)
        assert not any(name.startswith("wheels/") and not name.endswith(".whl") for name in archive.namelist())


def test_download_fetches_a_missing_wheel_and_names_one_it_cannot_get(tmp_path):
    from ssnrb.extension_zip import download_wheels

    (tmp_path / "blender_manifest.toml").write_text('wheels = ["./wheels/packaging-26.4-py3-none-any.whl"]\n')
    shutil.copy(ROOT / "wheel_hashes.toml", tmp_path)
    fetched = download_wheels(tmp_path, log=lambda line: None)
    assert fetched == [tmp_path / "wheels" / "packaging-26.4-py3-none-any.whl"]
    assert zipfile.ZipFile(fetched[0]).testzip() is None
    assert download_wheels(tmp_path, log=lambda line: None) == []  # present: nothing fetched again
    assert sorted(p.name for p in (tmp_path / "wheels").iterdir()) == ["packaging-26.4-py3-none-any.whl"]
    (tmp_path / "blender_manifest.toml").write_text('wheels = ["./wheels/packaging-0.0.1-py3-none-any.whl"]\n')
    with pytest.raises(SsnrbError, match="could not download packaging-0.0.1-py3-none-any.whl"):
        download_wheels(tmp_path, log=lambda line: None)
    assert sorted(p.name for p in (tmp_path / "wheels").iterdir()) == ["packaging-26.4-py3-none-any.whl"]


def test_png_writer_matches_an_independent_reader(tmp_path):
    """formats/png.py (the preview's PNG inside Blender, zlib only) read back by scikit-image."""
    import numpy as np
    from skimage.io import imread

    from ssnrb.formats.png import write_png

    image = np.random.default_rng(0).random((5, 7, 3))
    write_png(tmp_path / "x.png", image)
    back = imread(tmp_path / "x.png")
    assert back.shape == (5, 7, 3) and back.dtype == np.uint8
    assert np.array_equal(back, np.round(image * 255).astype(np.uint8))


# --- the wheels' hashes (wheel_hashes.toml, written by `ssnrb lock`) ---------------------------------------

def test_the_manifest_the_lock_and_the_hash_list_agree():
    hashes = wheel_hashes()
    locked = _locked()
    named = [Path(path).name for path in manifest_wheels()]
    assert sorted(hashes) == sorted(named)
    for file_name, entry in hashes.items():
        name, version, _ = _wheel(file_name)
        assert (entry["name"].lower(), entry["version"]) == (name, version) == (name, locked[name]), file_name
        assert len(entry["sha256"]) == 64 and int(entry["sha256"], 16) >= 0
    # what is on disk here (downloaded by package) is what the list records
    for file_name in named:
        if (ROOT / "wheels" / file_name).is_file():
            assert sha256_of(ROOT / "wheels" / file_name) == hashes[file_name]["sha256"], file_name


def _one_wheel_root(tmp_path, file_name, sha256=None):
    """A source folder whose manifest bundles one wheel, with its hash as recorded (or ``sha256``)."""
    root = tmp_path / "source"
    root.mkdir()
    shutil.copy(ROOT / "blender_manifest.toml", root)
    shutil.copy(ROOT / "__init__.py", root)
    _write_manifest_wheels(root, [file_name])
    entry = {**wheel_hashes()[file_name], **({"sha256": sha256} if sha256 else {})}
    (root / "wheel_hashes.toml").write_text(
        f'"{file_name}" = {{ name = "{entry["name"]}", version = "{entry["version"]}", sha256 = "{entry["sha256"]}" }}\n')
    return root


TQDM = "tqdm-4.70.1-py3-none-any.whl"


def test_a_download_whose_hash_differs_never_reaches_wheels(tmp_path):
    wrong = "0" * 64
    root = _one_wheel_root(tmp_path, TQDM, sha256=wrong)
    with pytest.raises(SsnrbError) as refused:
        download_wheels(root, log=lambda line: None)
    message = str(refused.value)
    assert TQDM in message and wrong in message
    assert wheel_hashes()[TQDM]["sha256"] in message  # the file's real hash, which the index serves
    assert list((root / "wheels").iterdir()) == []


def test_package_refuses_a_wheel_with_one_byte_changed(tmp_path):
    root = _one_wheel_root(tmp_path, TQDM)
    assert download_wheels(root, log=lambda line: None) == [root / "wheels" / TQDM]
    wheel = root / "wheels" / TQDM
    data = bytearray(wheel.read_bytes())
    data[len(data) // 2] ^= 0x01
    wheel.write_bytes(bytes(data))
    with pytest.raises(SsnrbError) as refused:
        build_extension_zips(tmp_path / "dist", log=lambda line: None, root=root)
    message = str(refused.value)
    print(message)
    assert str(wheel) in message and wheel_hashes()[TQDM]["sha256"] in message and sha256_of(wheel) in message
    assert not (tmp_path / "dist").exists() or list((tmp_path / "dist").iterdir()) == []
