"""Reading an exported dataset: one frame as named numpy arrays, a split as tensors for B.

``load_frame`` returns every channel of a frame by its contract name (HxW float32), the
screen texture channels (kH x kW) and the camera under ``CAMERA_VIEW_KEY`` /
``CAMERA_PROJECTION_KEY`` (4x4 float64, clip = P @ V @ [x, y, z, 1]).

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import SsnrbError
from ...formats import contract
from ...formats.camera import camera_ray_directions
from ...formats.exr import read_exr

CAMERA_VIEW_KEY = "camera.view"
CAMERA_PROJECTION_KEY = "camera.projection"

# Input layouts of B, (name, channel count) in order. Positions come first so that the
# model's learned position encoding can find them at fixed offsets.
OPAQUE_INPUT_LAYOUT = (("position", 3), ("normal", 3), ("albedo", 3), ("roughness", 1), ("coverage", 1),
                       ("view_direction", 3))
GLASS_INPUT_LAYOUT = (("front.position", 3), ("front.normal", 3), ("back.position", 3), ("back.normal", 3),
                      ("ior", 1), ("coverage", 1), ("view_direction", 3))

CACHE_DIR_NAME = ".ssnrb_cache"
CACHE_VERSION = 1
CACHE_META = "cache.json"


def layout_slice(layout, name: str) -> slice:
    start = 0
    for entry, count in layout:
        if entry == name:
            return slice(start, start + count)
        start += count
    raise KeyError(name)


def layout_channels(layout) -> int:
    return sum(count for _, count in layout)


OPAQUE_CHANNELS = layout_channels(OPAQUE_INPUT_LAYOUT)
GLASS_CHANNELS = layout_channels(GLASS_INPUT_LAYOUT)


@dataclass(frozen=True)
class SceneBounds:
    """The manifest's axis-aligned scene box; maps world positions to [-1, 1] and back."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    @classmethod
    def from_manifest(cls, manifest: dict) -> "SceneBounds":
        bounds = manifest["bounds"]
        return cls(tuple(float(v) for v in bounds["min"]), tuple(float(v) for v in bounds["max"]))

    def _shaped(self, like, values):
        # channel axis is the third from the end: (..., 3, H, W)
        if isinstance(like, np.ndarray):
            return np.asarray(values, dtype=like.dtype).reshape(3, 1, 1)
        import torch

        return torch.tensor(values, dtype=like.dtype, device=like.device).reshape(3, 1, 1)

    def normalise(self, positions):
        low, high = self._shaped(positions, self.low), self._shaped(positions, self.high)
        return (positions - low) / (high - low) * 2.0 - 1.0

    def denormalise(self, normalised):
        low, high = self._shaped(normalised, self.low), self._shaped(normalised, self.high)
        return (normalised + 1.0) * 0.5 * (high - low) + low


def _stack(arrays: dict[str, np.ndarray], groups: dict[str, tuple[str, ...]]) -> np.ndarray:
    names = contract.channel_names(groups)
    return np.stack([arrays[name] for name in names], axis=0)


def _read_camera(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise SsnrbError(f"{path} not found: the frame is unfinished (re-run the export to complete it)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as error:  # bad JSON or UTF-8, a 5000-digit number, nesting too deep
        raise SsnrbError(f"{path} is not valid JSON ({str(error)[:200]}); delete the frame folder and re-run "
                         f"the export")
    camera = meta.get("camera") if isinstance(meta, dict) else None
    try:
        view = np.asarray(camera["view"], dtype=np.float64)
        projection = np.asarray(camera["projection"], dtype=np.float64)
    except (KeyError, TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float range
        raise SsnrbError(f"{path}: expected the camera as {{\"camera\": {{\"view\": 4x4, \"projection\": 4x4}}}}; "
                         f"re-export the frame")
    if view.shape != (4, 4) or projection.shape != (4, 4) or not (np.isfinite(view).all() and np.isfinite(projection).all()):
        raise SsnrbError(f"{path}: camera V and P must be finite 4x4 matrices, got {view.shape} and {projection.shape}")
    return view, projection


def _check_finite(path: Path, channels: dict[str, np.ndarray]) -> None:
    # The exporter writes finite values only; a NaN would surface much later as a NaN training loss.
    damaged = [name for name, values in channels.items() if not np.isfinite(values).all()]
    if damaged:
        raise SsnrbError(f"{path}: NaN or infinite values in {', '.join(damaged[:4])}"
                         f"{' ...' if len(damaged) > 4 else ''}; delete the frame folder and re-run the export")


def load_frame(dataset_dir: os.PathLike | str, index: int, manifest: dict | None = None) -> dict[str, np.ndarray]:
    """One frame: every G-buffer channel and screen channel by contract name, plus the camera.

    Raises SsnrbError naming the file on a missing frame, missing channel, truncated EXR,
    wrong resolution or unknown manifest schema.
    """
    manifest = contract.read_manifest(dataset_dir) if manifest is None else manifest
    folder = contract.frame_dir(dataset_dir, index)
    view, projection = _read_camera(folder / contract.FRAME_META_FILE)
    glass_count = len(manifest["glass"])
    frame = read_exr(folder / contract.GBUFFER_FILE,
                           contract.channel_names(contract.gbuffer_groups(glass_count)))
    screen = read_exr(folder / contract.SCREEN_FILE, contract.channel_names(contract.SCREEN_GROUPS))
    resolution = manifest["settings"]["resolution"]
    k = manifest["settings"]["texture_scale"]
    # every channel, not just the first: a damaged header can give channels their own sampling
    shape = next((a.shape for a in frame.values() if a.shape != (resolution, resolution)), (resolution, resolution))
    if shape != (resolution, resolution):
        raise SsnrbError(f"{folder / contract.GBUFFER_FILE}: {'x'.join(map(str, shape))} pixels, the manifest says "
                         f"{resolution}x{resolution}; re-export the frame")
    screen_shape = next((a.shape for a in screen.values() if a.shape != (resolution * k, resolution * k)),
                        (resolution * k, resolution * k))
    if screen_shape != (resolution * k, resolution * k):
        raise SsnrbError(f"{folder / contract.SCREEN_FILE}: {'x'.join(map(str, screen_shape))} pixels, expected "
                         f"{resolution * k}x{resolution * k} (texture scale {k}); re-export the frame")
    for path, channels in ((folder / contract.GBUFFER_FILE, frame), (folder / contract.SCREEN_FILE, screen)):
        _check_finite(path, channels)
    frame.update(screen)
    frame[CAMERA_VIEW_KEY] = view
    frame[CAMERA_PROJECTION_KEY] = projection
    return frame


def generator_inputs(frame: dict[str, np.ndarray], glass_count: int, bounds: SceneBounds) -> dict[str, np.ndarray]:
    """What B and the lookup need (numpy, channels first), from named channels + camera.

    Needs only the opaque.{position, normal, albedo, roughness, coverage}, glass{i}.*,
    screen.albedo.* channels and the camera, so a rasterised (EEVEE) frame serves as well
    as an exported one: opaque (C,H,W), glass (L,Cg,H,W), glass_mask (1,H,W),
    screen (3,kH,kW), V, P (4,4). To feed a trained B, pass its own box
    (``inference.model_bounds(model)``): positions must be normalised as in training.
    """
    view, projection = frame[CAMERA_VIEW_KEY], frame[CAMERA_PROJECTION_KEY]
    height, width = frame["opaque.coverage"].shape
    _, directions = camera_ray_directions(view, projection, height, width)
    view_direction = directions.transpose(2, 0, 1).astype(np.float32)

    opaque_coverage = frame["opaque.coverage"][None]
    opaque = np.concatenate([
        bounds.normalise(_stack(frame, {"opaque.position": contract.XYZ})) * opaque_coverage,
        _stack(frame, {"opaque.normal": contract.XYZ}),
        _stack(frame, {"opaque.albedo": contract.RGB}),
        frame["opaque.roughness"][None],
        opaque_coverage,
        view_direction,
    ]).astype(np.float32)

    layers = []
    for slot in range(glass_count):
        prefix = f"glass{slot}."
        coverage = frame[prefix + "coverage"][None]
        layers.append(np.concatenate([
            bounds.normalise(_stack(frame, {prefix + "front.position": contract.XYZ})) * coverage,
            _stack(frame, {prefix + "front.normal": contract.XYZ}),
            bounds.normalise(_stack(frame, {prefix + "back.position": contract.XYZ})) * coverage,
            _stack(frame, {prefix + "back.normal": contract.XYZ}),
            (frame[prefix + "ior"][None] - 1.0) * coverage,  # vacuum reads 0, glass ~0.5
            coverage,
            view_direction * coverage,
        ]))
    glass = np.stack(layers).astype(np.float32)
    glass_mask = (glass[:, layout_slice(GLASS_INPUT_LAYOUT, "coverage")].max(axis=0) > 0.5).astype(np.float32)
    return {
        "opaque": opaque,
        "glass": glass,
        "glass_mask": glass_mask,
        "screen": _stack(frame, contract.SCREEN_GROUPS).astype(np.float16),  # the EXR holds half anyway
        "V": view.astype(np.float32),
        "P": projection.astype(np.float32),
    }


def refraction_targets(frame: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The ray-traced supervision of B (exported frames only), channels first."""
    return {
        "target_position": _stack(frame, {"target.position": contract.XYZ}).astype(np.float32),
        "target_valid": (frame["target.valid"][None] > 0.5).astype(np.float32),
        "target_uv": _stack(frame, {"target.uv": contract.UV}).astype(np.float32),
        "target_object_index": np.rint(frame["target.object_index"][None]).astype(np.float32),
        "target_albedo": _stack(frame, {"target.albedo": contract.RGB}).astype(np.float32),
    }


def frame_arrays(frame: dict[str, np.ndarray], glass_count: int, bounds: SceneBounds) -> dict[str, np.ndarray]:
    """Inputs and targets of one exported frame, from ``load_frame``'s named arrays."""
    return {**generator_inputs(frame, glass_count, bounds), **refraction_targets(frame)}


def load_object_textures(dataset_dir: os.PathLike | str, manifest: dict) -> list[np.ndarray]:
    """Albedo textures (3, tH, tW) in UV space, entry k for object index k + 1 (row 0 is v = 1).

    An object without UVs has no texture in the manifest (None): the UV method cannot
    texture it, so it reads black (a 1x1 zero texture). No texture at all is an error.
    """
    textures, found = [], 0
    for position, entry in enumerate(manifest["opaque_objects"]):
        index = entry.get("index") if isinstance(entry, dict) else None
        if index != position + 1:
            raise SsnrbError(f"{dataset_dir}/dataset.json: opaque_objects must be listed by object index 1, 2, ...; "
                             f"entry {position} has index {index!r}")
        relative = entry.get("texture")
        if not relative:
            textures.append(np.zeros((3, 1, 1), dtype=np.float32))
            continue
        channels = read_exr(Path(dataset_dir) / relative, ["albedo.r", "albedo.g", "albedo.b"])
        textures.append(np.stack([channels["albedo.r"], channels["albedo.g"], channels["albedo.b"]]))
        found += 1
    if not found:
        raise SsnrbError(f"{dataset_dir}: no opaque object has an albedo texture (under "
                         f"{contract.OBJECT_TEXTURES_DIR}/); the uv method needs objects with UV maps")
    return textures


ARRAY_NAMES = ("opaque", "glass", "glass_mask", "target_position", "target_valid", "target_uv",
               "target_object_index", "target_albedo", "screen", "V", "P")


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


