"""Writing a dataset folder safely: manifest under a lock, frames by atomic rename.

Pure Python (no bpy): the exporter, shard merging and the tests all use it.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import SsnrbError
from . import contract
from .exr import write_exr

LOCK_NAME = ".dataset.lock"


@contextmanager
def manifest_lock(dataset: Path):
    """Serialise manifest updates between processes writing shards into one folder."""
    with open(dataset / LOCK_NAME, "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def prepare_folder(dataset: Path) -> None:
    """Create the folder or check that it is ours to write into."""
    if dataset.exists() and not dataset.is_dir():
        raise SsnrbError(f"output {dataset} is a file, not a folder: choose another --out")
    foreign = [p.name for p in (dataset.iterdir() if dataset.is_dir() else ())
               if p.name not in (contract.MANIFEST_NAME, contract.FRAMES_DIR, LOCK_NAME,
                                 contract.OBJECT_TEXTURES_DIR) and not p.name.startswith(".")]
    if foreign and not (dataset / contract.MANIFEST_NAME).exists():
        raise SsnrbError(f"output folder {dataset} is not empty and holds no SSNRB dataset ({', '.join(foreign[:3])}"
                         f"{' ...' if len(foreign) > 3 else ''}): choose an empty or new folder")
    if (dataset / contract.MANIFEST_NAME).exists():
        # another tool's dataset.json (or one of another schema version): refuse before writing anything here
        try:
            contract.read_manifest(dataset)
        except SsnrbError as error:
            raise SsnrbError(f"{error}; nothing was written: choose an empty or new --out folder") from None
    try:
        (dataset / contract.FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SsnrbError(f"cannot create the output folder {dataset} ({error.strerror}): choose a writable --out")
    if not os.access(dataset, os.W_OK):
        raise SsnrbError(f"output folder {dataset} is not writable: choose another --out or fix its permissions")


FINGERPRINT_KEYS = ("settings", "glass", "opaque_objects", "bounds")


def _fingerprint(manifest: dict) -> dict:
    """What must agree for two runs to write one dataset (the .blend may have moved)."""
    scene = {k: manifest["scene"].get(k) for k in ("name", "content_hash")}
    return {"scene": scene, **{key: manifest[key] for key in FINGERPRINT_KEYS}}


def open_or_create_manifest(dataset: Path, manifest: dict) -> dict:
    """Write a new manifest, or check that the existing one describes the same bake."""
    path = dataset / contract.MANIFEST_NAME
    with manifest_lock(dataset):
        # a manifest write killed before its rename leaves its temporary file; every write holds this lock,
        # so none is in progress now
        for stale in dataset.glob(f".{contract.MANIFEST_NAME}.*.tmp"):
            stale.unlink(missing_ok=True)
        if path.exists():
            existing = contract.read_manifest(dataset)
            old, new = _fingerprint(existing), _fingerprint(manifest)
            for key in old:
                if old[key] != new[key]:
                    raise SsnrbError(
                        f"{path} belongs to another bake ({key} differs: {json.dumps(old[key])[:120]} vs "
                        f"{json.dumps(new[key])[:120]}); use a new --out folder, or delete the old dataset")
            return existing
        contract.atomic_write_json(path, manifest)
        return manifest


def frame_is_done(dataset: Path, index: int) -> bool:
    return (contract.frame_dir(dataset, index) / contract.FRAME_META_FILE).is_file()


def write_glass_meshes(dataset: Path, glass_mesh) -> list:
    """Each glass slot's triangles of a (L, T, 6, 3) array (zero rows as padding; all zeros: none) as a
    contract.GLASS_MESHES_DIR file named by the sha256 of its bytes, written atomically unless it exists already
    (a glass object that neither moves nor deforms is one file for the whole export) -> frame.json's
    contract.GLASS_MESH_META list: each slot's file name, or None."""
    folder = Path(dataset) / contract.GLASS_MESHES_DIR
    folder.mkdir(exist_ok=True)
    names = []
    for triangles in np.asarray(glass_mesh, np.float32):
        used = np.flatnonzero(triangles.reshape(len(triangles), -1).any(1))
        if not len(used):
            names.append(None)
            continue
        triangles = np.ascontiguousarray(triangles[:used[-1] + 1])
        name = hashlib.sha256(triangles.tobytes()).hexdigest() + ".npy"
        if not (folder / name).is_file():
            staging = folder / f".tmp-{name}-{os.getpid()}"
            with open(staging, "wb") as handle:
                np.save(handle, triangles)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(staging, folder / name)
        names.append(name)
    return names


def write_frame(dataset: Path, index: int, gbuffer: dict, screen: dict, beauty: dict | None, meta: dict,
                glass_mesh=None) -> None:
    """Write every file of a frame into a private folder, then rename it into place (``glass_mesh``: the glass
    objects' triangles, (L, T, 6, 3), or None for none: written by write_glass_meshes and named in frame.json)."""
    final = contract.frame_dir(dataset, index)
    staging = final.parent / f".tmp-{final.name}-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    try:
        staging.mkdir(parents=True)
        write_exr(staging / contract.GBUFFER_FILE, gbuffer, contract.is_full_precision)
        write_exr(staging / contract.SCREEN_FILE, screen, lambda name: False)
        if beauty is not None:
            write_exr(staging / contract.BEAUTY_FILE, beauty)
        if glass_mesh is not None:  # the meshes before the frame that names them
            meta = {**meta, contract.GLASS_MESH_META: write_glass_meshes(dataset, glass_mesh)}
        contract.atomic_write_json(staging / contract.FRAME_META_FILE, meta)
        for child in staging.iterdir():  # data on disk before the rename makes the frame visible
            with open(child, "rb") as handle:
                os.fsync(handle.fileno())
    except OSError as error:
        shutil.rmtree(staging, ignore_errors=True)
        reason = "the disk is full" if error.errno == errno.ENOSPC else error.strerror or str(error)
        raise SsnrbError(f"cannot write frame {index} into {dataset} ({reason}); the finished frames are kept: "
                         f"free some space and re-run the same command to continue") from error
    if final.exists():  # an interrupted run left a folder without frame.json: replace it
        shutil.rmtree(final)
    os.rename(staging, final)


def write_reference(dataset: Path, index: int, reference: dict, settings: dict) -> None:
    """A finished frame's reference beauty (contract.REFERENCE_FILE, atomic), with how it was rendered in frame.json."""
    folder = contract.frame_dir(dataset, index)
    write_exr(folder / contract.REFERENCE_FILE, reference)
    meta_path = folder / contract.FRAME_META_FILE
    meta = json.loads(meta_path.read_text())
    contract.atomic_write_json(meta_path, {**meta, "reference": settings})


def reference_settings(dataset: Path, index: int) -> dict | None:
    """How frame ``index``'s reference beauty was rendered ({spp, denoise}), None where it has none."""
    folder = contract.frame_dir(dataset, index)
    meta_path = folder / contract.FRAME_META_FILE
    if not (folder / contract.REFERENCE_FILE).is_file() or not meta_path.is_file():
        return None
    return json.loads(meta_path.read_text()).get("reference")


def remove_stale_staging(dataset: Path, indices) -> None:
    frames = dataset / contract.FRAMES_DIR
    wanted = {contract.frame_dir_name(i) for i in indices}
    for path in frames.glob(".tmp-*"):
        if path.name.split("-")[1] in wanted:
            shutil.rmtree(path, ignore_errors=True)


def mark_frames_done(dataset: Path, indices=None) -> dict:
    """Record finished frames in the manifest; indices=None rescans every frame folder."""
    with manifest_lock(dataset):
        manifest = contract.read_manifest(dataset)
        keys = manifest["frames"].keys() if indices is None else [str(i) for i in indices]
        for key in keys:
            frame = manifest["frames"][key]
            if frame["status"] != "done" and frame_is_done(dataset, int(key)):
                frame["status"] = "done"
        contract.atomic_write_json(dataset / contract.MANIFEST_NAME, manifest)
        return manifest


# The manifest's fields that describe the data (see dataset_file_digests); `frames` holds each frame's seed,
# split and status. Left out: scene.file and blender_version (where the bake came from, not what it holds).
DIGEST_MANIFEST_KEYS = ("schema", "schema_version", "settings", "glass", "roles", "opaque_objects", "bounds",
                        "variation", "frames")
VOLATILE_FRAME_KEYS = ("render_seconds",)  # frame.json's wall-clock timings: differ run to run


def dataset_file_digests(dataset: os.PathLike | str) -> dict[str, str]:
    """sha256 (hex) of each part of a dataset that describes its data, by its path in the folder.

    - ``dataset.json``: the manifest's DIGEST_MANIFEST_KEYS and scene.name / scene.content_hash, as sorted-key
      JSON (the frames' status included, since readers take only "done" frames);
    - every file under ``frames/`` and ``object_textures/``, byte for byte, except ``frame.json``, which counts
      as sorted-key JSON without VOLATILE_FRAME_KEYS.

    Not covered: the export logs, the lock file, and every name starting with "." (staging folders and temp
    files of writes in progress, which no reader opens); nor anything else at the top level (e.g.
    ``.ssnrb_cache``). Exports of the same scene and settings are bit-identical otherwise (Cycles is
    deterministic for a fixed seed on one machine), so a killed and resumed export matches an unbroken one.
    """
    dataset = Path(dataset)
    manifest = contract.read_manifest(dataset)
    content = {key: manifest.get(key) for key in DIGEST_MANIFEST_KEYS}
    content["scene"] = {key: manifest["scene"].get(key) for key in ("name", "content_hash")}
    parts = {contract.MANIFEST_NAME: hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()}
    for top in (contract.FRAMES_DIR, contract.OBJECT_TEXTURES_DIR):
        root = dataset / top
        for path in sorted(root.rglob("*")) if root.is_dir() else ():
            name = path.relative_to(dataset)
            if any(part.startswith(".") for part in name.parts) or not path.is_file():
                continue
            if path.name == contract.FRAME_META_FILE:
                meta = {k: v for k, v in json.loads(path.read_text()).items() if k not in VOLATILE_FRAME_KEYS}
                data = json.dumps(meta, sort_keys=True).encode()
            else:
                data = path.read_bytes()
            parts[name.as_posix()] = hashlib.sha256(data).hexdigest()
    return parts


def dataset_digest(dataset: os.PathLike | str) -> str:
    """One sha256 (hex) over dataset_file_digests, in sorted path order: equal digests, equal data."""
    digest = hashlib.sha256()
    for name, value in sorted(dataset_file_digests(dataset).items()):
        digest.update(f"{name}\0{value}\n".encode())
    return digest.hexdigest()
