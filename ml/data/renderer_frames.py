"""One split for R: B's inputs and targets plus the path-traced beauty (and direct light), held in memory."""

from __future__ import annotations

import numpy as np
import torch
from ...errors import SsnrbError
from ...formats import contract
from .refraction_frames import RefractionFrames
from ...formats.dataset_folder import reference_settings
from ...formats.exr import read_exr


def load_beauty(dataset_dir, index: int) -> np.ndarray:
    """(3,H,W) float32 linear HDR path-traced image of one frame."""
    path = contract.frame_dir(dataset_dir, index) / contract.BEAUTY_FILE
    if not path.is_file():
        raise SsnrbError(f"{path} not found: R learns from the path-traced beauty image; re-export the dataset "
                         f"without --no-beauty")
    channels = read_exr(path, contract.channel_names(contract.BEAUTY_GROUPS))
    beauty = np.stack([channels[f"beauty.{c}"] for c in contract.RGB]).astype(np.float32)
    if not np.isfinite(beauty).all():
        raise SsnrbError(f"{path}: the beauty image holds NaN or infinite values; re-render the frame")
    return beauty


def load_reference(dataset_dir, index: int) -> np.ndarray | None:
    """(3,H,W) float32: a test frame's reference beauty (export --reference-spp), or None where it has none."""
    path = contract.frame_dir(dataset_dir, index) / contract.REFERENCE_FILE
    if not path.is_file():
        return None
    channels = read_exr(path, contract.channel_names(contract.REFERENCE_GROUPS))
    reference = np.stack([channels[f"reference.{c}"] for c in contract.RGB]).astype(np.float32)
    if not np.isfinite(reference).all():
        raise SsnrbError(f"{path}: the reference image holds NaN or infinite values; delete it and export again")
    return reference


def load_direct(dataset_dir, index: int) -> np.ndarray:
    path = contract.frame_dir(dataset_dir, index) / contract.GBUFFER_FILE
    channels = read_exr(path, [f"direct.{c}" for c in contract.RGB])
    return np.stack([channels[f"direct.{c}"] for c in contract.RGB]).astype(np.float32)


class RendererFrames:
    """One split for R: RefractionFrames (B's inputs and targets) plus beauty (and direct light).

    ``batch(positions)`` is RefractionFrames.batch with ``beauty`` (B,3,H,W) linear HDR,
    ``reference`` (B,3,H,W) where every frame of the split has its reference beauty (test frames
    exported with --reference-spp), and, with ``with_direct``, ``direct`` (B,3,H,W). Images are
    held in memory.
    """

    def __init__(self, dataset_dir, split: str, cache: bool = True, manifest: dict | None = None,
                 with_direct: bool = False):
        self.frames = RefractionFrames(dataset_dir, split, cache=cache, manifest=manifest)
        self.dataset_dir = self.frames.dataset_dir
        self.manifest = self.frames.manifest
        self.split = split
        self.frame_indices = self.frames.frame_indices
        self.beauty = np.stack([load_beauty(dataset_dir, i) for i in self.frame_indices])
        references = [load_reference(dataset_dir, i) for i in self.frame_indices]
        complete = bool(references) and all(r is not None for r in references)
        self.reference = np.stack(references) if complete else None
        spps = {(reference_settings(dataset_dir, i) or {}).get("spp") for i in self.frame_indices} \
            if complete else set()
        self.reference_spp = spps.pop() if len(spps) == 1 else None  # None: none, or mixed
        self.direct = np.stack([load_direct(dataset_dir, i) for i in self.frame_indices]) if with_direct else None

    def __len__(self) -> int:
        return len(self.frames)

    def batch(self, positions) -> dict:
        out = self.frames.batch(positions)
        positions = np.asarray(positions, dtype=np.int64)
        out["beauty"] = torch.from_numpy(np.ascontiguousarray(self.beauty[positions]))
        if self.reference is not None:
            out["reference"] = torch.from_numpy(np.ascontiguousarray(self.reference[positions]))
        if self.direct is not None:
            out["direct"] = torch.from_numpy(np.ascontiguousarray(self.direct[positions]))
        return out

    def object_textures(self) -> list:
        return self.frames.object_textures()


