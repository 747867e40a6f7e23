"""A split of an exported dataset as tensors for B (frames read by formats/frames.py).

``frame.json`` holds the camera as the exporter writes it (ssnrb_addon/apply_state.py):
``{"camera": {"view": 4x4, "projection": 4x4, "near", "far", ...}}``, rows first.

``RefractionFrames`` assembles the inputs of the R-buffer generator B. B sees only
channels that a rasteriser (EEVEE) produces the same way as Cycles: positions
(normalised by the manifest bounds), normals, albedo, roughness, coverage, IOR and the
per-pixel view direction computed from the camera. Direct lighting, UV, object index and
raw depth are deliberately left out (they differ between renderers or leak the target).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from ...errors import SsnrbError
from ...formats import contract
from ...formats.frames import (GLASS_AS_OBJECTS, GLASS_AS_STORED, SceneBounds, frame_arrays, glass_mesh_names,
                               glass_mesh_rows, load_frame, load_object_textures, stored_peel_count)


CACHE_DIR_NAME = ".ssnrb_cache"
CACHE_VERSION = 3  # 2: glass_mesh; 3: one glass_mesh for a split whose frames name the same triangles
CACHE_META = "cache.json"


ARRAY_NAMES = ("opaque", "glass", "glass_mask", "target_position", "target_valid", "target_uv",
               "target_object_index", "target_albedo", "screen", "V", "P", "glass_mesh")
PEEL_SLOT = "glass_slot"  # a peel frame's (K, H, W) glass slot of each peel, -1 where it is empty
INTEGER_ARRAYS = (PEEL_SLOT,)


def _cache_key(manifest: dict, split: str, frames: list[int], glass_as: str, shared_mesh: bool) -> str:
    identity = {
        "cache_version": CACHE_VERSION, "glass_as": glass_as, "shared_mesh": shared_mesh,
        "content_hash": manifest["scene"].get("content_hash") if isinstance(manifest["scene"], dict) else None,
        "settings": manifest["settings"], "glass": manifest["glass"], "bounds": manifest["bounds"],
        "split": split, "frames": {str(i): manifest["frames"][str(i)] for i in frames},
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


class RefractionFrames:
    """The frames of one split, decoded once and held as arrays (in memory or memory-mapped).

    ``frame[i]`` and ``batch(indices)`` return dicts of torch tensors:
    opaque (C,H,W), glass (L,Cg,H,W) in manifest slot order, glass_mask (1,H,W),
    target_position (3,H,W) in scene units, target_valid (1,H,W), target_uv (2,H,W),
    target_object_index (1,H,W), target_albedo (3,H,W), screen (3,kH,kW), V and P (4,4).
    A batch adds a leading batch axis to each.

    ``glass_as="stored"`` keeps a peel dataset's glass as its depth peels (formats/glass_peels.py): glass
    (K,Cg,H,W), K the most peels of any frame of the split (the others padded with empty peels), and
    ``glass_slot`` (K,H,W) int64, each peel's glass slot (-1 where empty). That is what a B that packs its glass
    (config ``glass_slots``) and the prior read to the same answers, at a size that follows how many glass
    objects overlap, not how many there are. A per-object dataset gives its layers either way.

    With ``cache=True`` the arrays are written once as .npy files under
    ``DATASET/.ssnrb_cache/`` (atomically) and memory-mapped on later loads; an
    unwritable dataset folder falls back to memory.
    """

    def __init__(self, dataset_dir: os.PathLike | str, split: str, cache: bool = True, manifest: dict | None = None,
                 glass_as: str = GLASS_AS_OBJECTS):
        self.dataset_dir = Path(dataset_dir)
        self.manifest = contract.read_manifest(dataset_dir) if manifest is None else manifest
        self.split = split
        self.peels = (glass_as == GLASS_AS_STORED
                      and contract.glass_layout(self.manifest) == contract.GLASS_LAYOUT_PEELS)
        self.glass_as = GLASS_AS_STORED if self.peels else GLASS_AS_OBJECTS
        self.array_names = ARRAY_NAMES + ((PEEL_SLOT,) if self.peels else ())
        self.frame_indices = contract.frames_of_split(self.manifest, split)
        if not self.frame_indices:
            raise SsnrbError(f"{dataset_dir}: the {split!r} split has no finished frames "
                             f"({len(contract.done_frames(self.manifest))} frames done in all; frame i is in "
                             f"'val' when i % 10 == 8, 'test' when 9, else 'train')")
        self.glass_count = len(self.manifest["glass"])
        if self.glass_count == 0:
            raise SsnrbError(f"{dataset_dir}: the manifest lists no glass objects; mark at least one object "
                             f"as refractive and re-export")
        self.bounds = SceneBounds.from_manifest(self.manifest)
        self.num_objects = len(self.manifest["opaque_objects"])
        self.peel_count = (max([stored_peel_count(self.dataset_dir, index) for index in self.frame_indices] + [1])
                           if self.peels else None)
        # the triangles' files each frame names: all the same (glass that neither moves nor deforms, the orbit
        # camera's case) and the split holds them once, not once a frame (19 MB a frame for 500 small objects)
        self._mesh_names = [glass_mesh_names(self.dataset_dir, index) for index in self.frame_indices]
        self.shared_mesh = (all(names is not None for names in self._mesh_names)
                            and all(names == self._mesh_names[0] for names in self._mesh_names))
        self.arrays = self._load(cache)
        self._object_textures = None

    def __len__(self) -> int:
        return len(self.frame_indices)

    def __getitem__(self, position: int) -> dict:
        return self.batch([position], squeeze=True)

    def batch(self, positions, squeeze: bool = False) -> dict:
        import torch

        positions = np.asarray(positions, dtype=np.int64)
        out = {}
        for name in self.array_names:
            rows = np.zeros_like(positions) if name == "glass_mesh" and self.shared_mesh else positions
            values = np.ascontiguousarray(self.arrays[name][rows],
                                          dtype=np.int64 if name in INTEGER_ARRAYS else np.float32)
            out[name] = torch.from_numpy(values[0] if squeeze else values)
        out["frame_index"] = torch.as_tensor(np.asarray(self.frame_indices)[positions])
        if squeeze:
            out["frame_index"] = out["frame_index"][0]
        return out

    def object_textures(self) -> list:
        """Per-object UV-space albedo textures as tensors (3, tH, tW), loaded on first use."""
        import torch

        if self._object_textures is None:
            self._object_textures = [torch.from_numpy(t.astype(np.float32))
                                     for t in load_object_textures(self.dataset_dir, self.manifest)]
        return self._object_textures

    # -- loading -------------------------------------------------------------------------

    def _frames(self):
        # every frame's triangles padded to the split's longest glass object (one that deforms may change its count)
        mesh_rows = max(glass_mesh_rows(self.dataset_dir, index, names)
                        for index, names in zip(self.frame_indices, self._mesh_names))
        for index in self.frame_indices:
            arrays = frame_arrays(load_frame(self.dataset_dir, index, self.manifest, glass_as=self.glass_as),
                                  self.glass_count, self.bounds)
            mesh = arrays["glass_mesh"]
            if mesh.shape[1] < mesh_rows:  # zero rows are no triangle
                arrays["glass_mesh"] = np.zeros(mesh.shape[:1] + (mesh_rows,) + mesh.shape[2:], mesh.dtype)
                arrays["glass_mesh"][:, :mesh.shape[1]] = mesh
            if self.peels:  # every frame of the split as many peels: the added ones cover nothing
                glass, slot = arrays["glass"], arrays[PEEL_SLOT]
                arrays["glass"] = np.zeros((self.peel_count,) + glass.shape[1:], glass.dtype)
                arrays["glass"][:len(glass)] = glass
                arrays[PEEL_SLOT] = np.full((self.peel_count,) + slot.shape[1:], -1, np.int32)
                arrays[PEEL_SLOT][:len(slot)] = slot
            yield arrays

    def _load(self, cache: bool) -> dict[str, np.ndarray]:
        if not cache:
            frames = list(self._frames())
            return {name: np.stack([f[name] for f in (frames[:1] if self._held_once(name) else frames)])
                    for name in self.array_names}
        # the peels' arrays beside the per-object ones: score and training may read one dataset both ways
        folder = self.dataset_dir / CACHE_DIR_NAME / (self.split + ("-peels" if self.peels else ""))
        key = _cache_key(self.manifest, self.split, self.frame_indices, self.glass_as, self.shared_mesh)
        cached = self._open_cache(folder, key)
        if cached is not None:
            return cached
        try:
            self._write_cache(folder, key)
        except OSError:  # a read-only dataset (shared drive, farm): keep everything in memory
            return self._load(cache=False)
        opened = self._open_cache(folder, key)
        # None: another process rewrote the cache meanwhile (torchrun on several machines, one shared dataset)
        return opened if opened is not None else self._load(cache=False)

    def _held_once(self, name: str) -> bool:
        return name == "glass_mesh" and self.shared_mesh

    def _open_cache(self, folder: Path, key: str):
        try:
            meta = json.loads((folder / CACHE_META).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        if meta.get("key") != key:
            return None
        try:
            return {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in self.array_names}
        except (OSError, ValueError):
            return None

    def _write_cache(self, folder: Path, key: str) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / CACHE_META).unlink(missing_ok=True)  # the meta file is the commit marker: drop it first
        outputs, temporaries = {}, {}
        try:
            for position, arrays in enumerate(self._frames()):
                if position == 0:  # one memory-mapped file per array, filled frame by frame: flat memory
                    for name in self.array_names:
                        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".npy", dir=folder)
                        os.close(fd)
                        contract.readable_by_others(tmp)
                        temporaries[name] = tmp
                        outputs[name] = np.lib.format.open_memmap(
                            tmp, mode="w+", dtype=arrays[name].dtype,
                            shape=(1 if self._held_once(name) else len(self),) + arrays[name].shape)
                for name in self.array_names:
                    if not (position and self._held_once(name)):
                        outputs[name][position] = arrays[name]
            for name in self.array_names:
                outputs[name].flush()
                del outputs[name]
                os.replace(temporaries.pop(name), folder / f"{name}.npy")
        finally:
            for tmp in temporaries.values():
                Path(tmp).unlink(missing_ok=True)
        contract.atomic_write_json(folder / CACHE_META, {"key": key, "frames": self.frame_indices})
def supervised_mask(batch: dict):
    """Where B is supervised: glass pixels whose refracted path reached an opaque surface (bool tensor)."""
    return (batch["glass_mask"] > 0.5) & (batch["target_valid"] > 0.5)


