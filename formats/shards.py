"""Merge shard folders (``export --shard i/N --out DIR_i`` on several machines) into one."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..errors import SsnrbError
from . import contract, dataset_folder


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:  # another file system: copy instead
        shutil.copy2(source, target)


def merge_shards(shards: list[str], out: str) -> dict:
    """Frames are taken from whichever shard finished them; the manifests must agree."""
    out_path = Path(out).resolve()
    manifests = [(Path(s), contract.read_manifest(s)) for s in shards]
    reference = manifests[0][1]
    for path, manifest in manifests[1:]:
        for key, value in dataset_folder._fingerprint(manifest).items():
            if value != dataset_folder._fingerprint(reference)[key]:
                raise SsnrbError(f"shard {path} is from another bake than {manifests[0][0]} ({key} differs): "
                                 f"merge only shards of one export command")
    dataset_folder.prepare_folder(out_path)
    merged = dataset_folder.open_or_create_manifest(out_path, {**reference, "frames": {
        k: {**v, "status": "pending"} for k, v in reference["frames"].items()}})
    for path, manifest in manifests:
        meshes = path / contract.GLASS_MESHES_DIR  # before the frames that name them
        if meshes.is_dir():
            (out_path / contract.GLASS_MESHES_DIR).mkdir(exist_ok=True)
            for file in meshes.glob("*.npy"):  # named by their content: one of a name is all of them
                if not (out_path / contract.GLASS_MESHES_DIR / file.name).exists():
                    _link_or_copy(file, out_path / contract.GLASS_MESHES_DIR / file.name)
        for index in contract.done_frames(manifest):
            if dataset_folder.frame_is_done(out_path, index):
                continue
            source = contract.frame_dir(path, index)
            staging = out_path / contract.FRAMES_DIR / f".tmp-{source.name}-{os.getpid()}"
            shutil.rmtree(staging, ignore_errors=True)
            staging.mkdir()
            for file in source.iterdir():
                _link_or_copy(file, staging / file.name)
            os.rename(staging, contract.frame_dir(out_path, index))
        textures = path / contract.OBJECT_TEXTURES_DIR
        if textures.is_dir():
            (out_path / contract.OBJECT_TEXTURES_DIR).mkdir(exist_ok=True)
            for file in textures.glob("*.exr"):
                if not (out_path / contract.OBJECT_TEXTURES_DIR / file.name).exists():
                    _link_or_copy(file, out_path / contract.OBJECT_TEXTURES_DIR / file.name)
    merged = dataset_folder.mark_frames_done(out_path)
    done = len(contract.done_frames(merged))
    print(f"merged {len(shards)} shard(s): {done}/{len(merged['frames'])} frames done -> {out_path}")
    return merged
