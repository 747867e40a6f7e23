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
from ...formats.frames import SceneBounds, frame_arrays, load_frame, load_object_textures


CACHE_DIR_NAME = ".ssnrb_cache"
CACHE_VERSION = 2  # 2: glass_mesh
CACHE_META = "cache.json"


ARRAY_NAMES = ("opaque", "glass", "glass_mask", "target_position", "target_valid", "target_uv",
               "target_object_index", "target_albedo", "screen", "V", "P", "glass_mesh")


def _cache_key(manifest: dict, split: str, frames: list[int]) -> str:
    identity = {
        "cache_version": CACHE_VERSION,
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

    With ``cache=True`` the arrays are written once as .npy files under
    ``DATASET/.ssnrb_cache/`` (atomically) and memory-mapped on later loads; an
    unwritable dataset folder falls back to memory.
    """

    def __init__(self, dataset_dir: os.PathLike | str, split: str, cache: bool = True, manifest: dict | None = None):
        self.dataset_dir = Path(dataset_dir)
        self.manifest = contract.read_manifest(dataset_dir) if manifest is None else manifest
        self.split = split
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
        for name in ARRAY_NAMES:
            values = np.ascontiguousarray(self.arrays[name][positions], dtype=np.float32)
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
        for index in self.frame_indices:
            yield frame_arrays(load_frame(self.dataset_dir, index, self.manifest), self.glass_count, self.bounds)

    def _load(self, cache: bool) -> dict[str, np.ndarray]:
        if not cache:
            frames = list(self._frames())
            return {name: np.stack([f[name] for f in frames]) for name in ARRAY_NAMES}
        folder = self.dataset_dir / CACHE_DIR_NAME / self.split
        key = _cache_key(self.manifest, self.split, self.frame_indices)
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

    @staticmethod
    def _open_cache(folder: Path, key: str):
        try:
            meta = json.loads((folder / CACHE_META).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        if meta.get("key") != key:
            return None
        try:
            return {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in ARRAY_NAMES}
        except (OSError, ValueError):
            return None

    def _write_cache(self, folder: Path, key: str) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / CACHE_META).unlink(missing_ok=True)  # the meta file is the commit marker: drop it first
        outputs, temporaries = {}, {}
        try:
            for position, arrays in enumerate(self._frames()):
                if position == 0:  # one memory-mapped file per array, filled frame by frame: flat memory
                    for name in ARRAY_NAMES:
                        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".npy", dir=folder)
                        os.close(fd)
                        contract.readable_by_others(tmp)
                        temporaries[name] = tmp
                        outputs[name] = np.lib.format.open_memmap(
                            tmp, mode="w+", dtype=arrays[name].dtype, shape=(len(self),) + arrays[name].shape)
                for name in ARRAY_NAMES:
                    outputs[name][position] = arrays[name]
            for name in ARRAY_NAMES:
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


