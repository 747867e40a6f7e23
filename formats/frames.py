"""One exported frame as named numpy arrays, and B's inputs assembled from it (numpy only: both sides use it).

``load_frame`` returns every channel of a frame by its contract name (HxW float32), the
screen texture channels (kH x kW) and the camera under ``CAMERA_VIEW_KEY`` /
``CAMERA_PROJECTION_KEY`` (4x4 float64, clip = P @ V @ [x, y, z, 1]). ``generator_inputs``
builds B's input layout from such a frame, whether it came from a Cycles export or from
the EEVEE preview; the trainer's tensors (ml/data/refraction_frames.py) and the Blender side's ONNX
inference (ssnrb_addon/onnx_inference.py) both start here.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SsnrbError
from . import contract, glass_peels
from .camera import camera_ray_directions
from .exr import channel_names, read_exr


CAMERA_VIEW_KEY = "camera.view"
CAMERA_PROJECTION_KEY = "camera.projection"
GLASS_MESH_KEY = "glass_mesh"  # the glass objects' triangles (contract.GLASS_MESHES_DIR), where a frame has them


# Input layouts of B, (name, channel count) in order. Positions come first so that the
# model's learned position encoding can find them at fixed offsets.
OPAQUE_INPUT_LAYOUT = (("position", 3), ("normal", 3), ("albedo", 3), ("roughness", 1), ("coverage", 1),
                       ("view_direction", 3))
GLASS_INPUT_LAYOUT = (("front.position", 3), ("front.normal", 3), ("back.position", 3), ("back.normal", 3),
                      ("ior", 1), ("coverage", 1), ("view_direction", 3))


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
        # a tensor (the trainer's): its own new_tensor keeps its dtype and device, and this layer imports no torch
        return like.new_tensor(values).reshape(3, 1, 1)

    def normalise(self, positions):
        low, high = self._shaped(positions, self.low), self._shaped(positions, self.high)
        return (positions - low) / (high - low) * 2.0 - 1.0

    def denormalise(self, normalised):
        low, high = self._shaped(normalised, self.low), self._shaped(normalised, self.high)
        return (normalised + 1.0) * 0.5 * (high - low) + low


def _stack(arrays: dict[str, np.ndarray], groups: dict[str, tuple[str, ...]]) -> np.ndarray:
    names = contract.channel_names(groups)
    return np.stack([arrays[name] for name in names], axis=0)


def _read_meta(path: Path) -> dict:
    if not path.is_file():
        raise SsnrbError(f"{path} not found: the frame is unfinished (re-run the export to complete it)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as error:  # bad JSON or UTF-8, a 5000-digit number, nesting too deep
        raise SsnrbError(f"{path} is not valid JSON ({str(error)[:200]}); delete the frame folder and re-run "
                         f"the export")
    return meta


def _read_camera(path: Path, meta) -> tuple[np.ndarray, np.ndarray]:
    """The camera of frame.json ``path`` (its parsed ``meta``) as float64 (V, P)."""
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


GLASS_AS_OBJECTS, GLASS_AS_STORED = "objects", "stored"  # read_gbuffer's glass layers: one per slot, or as the file holds them


def load_frame(dataset_dir: os.PathLike | str, index: int, manifest: dict | None = None,
               glass_as: str = GLASS_AS_OBJECTS) -> dict[str, np.ndarray]:
    """One frame: every G-buffer channel and screen channel by contract name, plus the camera; the glass layers
    as read_gbuffer's ``glass_as`` says.

    Raises SsnrbError naming the file on a missing frame, missing channel, truncated EXR,
    wrong resolution or unknown manifest schema.
    """
    manifest = contract.read_manifest(dataset_dir) if manifest is None else manifest
    folder = contract.frame_dir(dataset_dir, index)
    meta = _read_meta(folder / contract.FRAME_META_FILE)
    view, projection = _read_camera(folder / contract.FRAME_META_FILE, meta)
    glass_count = len(manifest["glass"])
    frame = read_gbuffer(dataset_dir, index, manifest, glass_as=glass_as)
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
    mesh_path = folder / contract.GLASS_MESH_FILE
    if isinstance(meta, dict) and meta.get(contract.GLASS_MESH_META) is not None:
        frame[GLASS_MESH_KEY] = _glass_meshes_of(Path(dataset_dir), folder / contract.FRAME_META_FILE,
                                                 meta[contract.GLASS_MESH_META], glass_count)
    elif mesh_path.is_file():  # a frame written before the meshes were stored once per object
        frame[GLASS_MESH_KEY] = _read_glass_mesh(mesh_path, glass_count)
    return frame


def glass_mesh_names(dataset_dir: os.PathLike | str, index: int):
    """frame.json's contract.GLASS_MESH_META of frame ``index`` as it stands (a list per glass slot), or None for a
    frame that names no triangles' files or cannot be read (load_frame says why)."""
    try:
        meta = json.loads((contract.frame_dir(dataset_dir, index) / contract.FRAME_META_FILE)
                          .read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    return meta.get(contract.GLASS_MESH_META) if isinstance(meta, dict) else None


def glass_mesh_rows(dataset_dir: os.PathLike | str, index: int, names=None) -> int:
    """The triangle rows T of frame ``index``'s (L, T, 6, 3) glass triangles as load_frame pads them (``names``: its
    glass_mesh_names, where read already): each named file read once per process (load_frame then reuses it), or
    the header of a frame written before; 1 for a frame without them. A damaged or missing file is an SsnrbError
    naming it; a malformed list is left to load_frame to refuse."""
    if isinstance(names, list):
        return max([len(_read_mesh_file(Path(dataset_dir) / contract.GLASS_MESHES_DIR / name))
                    for name in names if isinstance(name, str) and _MESH_NAME.fullmatch(name)] + [1])
    path = contract.frame_dir(dataset_dir, index) / contract.GLASS_MESH_FILE
    try:
        return max(int(np.load(path, mmap_mode="r").shape[1]), 1) if path.is_file() else 1
    except (OSError, ValueError, IndexError):
        return 1  # load_frame names the damaged file


_MESH_NAME = re.compile(r"[0-9a-f]{64}\.npy")


def _glass_meshes_of(dataset: Path, meta_path: Path, names, glass_count: int) -> np.ndarray:
    """The (L, T, 6, 3) float32 triangles frame.json's contract.GLASS_MESH_META names (formats/dataset_folder
    .write_glass_meshes), zero rows as padding to the longest, as the exporter had them."""
    if (not isinstance(names, list) or len(names) != glass_count
            or not all(name is None or (isinstance(name, str) and _MESH_NAME.fullmatch(name)) for name in names)):
        raise SsnrbError(f"{meta_path}: {contract.GLASS_MESH_META!r} must name a {contract.GLASS_MESHES_DIR} file or "
                         f"null for each of the {glass_count} glass slots; delete the frame folder and re-run the "
                         f"export")
    meshes = [None if name is None else _read_mesh_file(dataset / contract.GLASS_MESHES_DIR / name) for name in names]
    longest = max((len(mesh) for mesh in meshes if mesh is not None), default=1)
    array = np.zeros((glass_count, longest, 6, 3), np.float32)
    for slot, mesh in enumerate(meshes):
        if mesh is not None:
            array[slot, :len(mesh)] = mesh
    return array


def _read_mesh_file(path: Path) -> np.ndarray:
    try:
        stat = path.stat()
    except OSError:
        raise SsnrbError(f"{path}: not found (a frame names these glass triangles); re-export the frames that use "
                         f"it, or copy the dataset's {contract.GLASS_MESHES_DIR} folder with it") from None
    return _mesh_file(str(path), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=4096)
def _mesh_file(path: str, size: int, modified: int) -> np.ndarray:
    """One glass object's triangles, read once per process (``size`` and ``modified`` key a changed file anew),
    checked against the content hash its name is."""
    try:
        mesh = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise SsnrbError(f"{path}: not a readable array ({error}); re-export the frames that use it") from error
    if (mesh.dtype != np.float32 or mesh.ndim != 3 or mesh.shape[1:] != (6, 3) or not np.isfinite(mesh).all()
            or hashlib.sha256(np.ascontiguousarray(mesh).tobytes()).hexdigest() + ".npy" != Path(path).name):
        raise SsnrbError(f"{path}: damaged (not the float32 (T, 6, 3) glass triangles its name is the hash of); "
                         f"delete it and re-export the frames that use it")
    mesh.setflags(write=False)
    return mesh


def read_gbuffer(dataset_dir: os.PathLike | str, index: int, manifest: dict,
                 channels: list[str] | None = None, glass_as: str = GLASS_AS_OBJECTS) -> dict[str, np.ndarray]:
    """Frame ``index``'s G-buffer channels by contract name (``channels``, default all); a missing channel is an
    SsnrbError naming the file. The glass layers: ``glass_as`` "objects" one ``glass{slot}.*`` group per slot
    whichever layout the file holds them in (formats/glass_peels.py); "stored" as the file holds them, its depth
    peels ``peel{k}.*`` as they are in a peel dataset (what a B that packs its glass and the prior read, at a cost
    that follows the overlap, not the objects). ``channels`` names per-slot glass channels either way."""
    if glass_as not in (GLASS_AS_OBJECTS, GLASS_AS_STORED):
        raise ValueError(f"glass_as must be {GLASS_AS_OBJECTS!r} or {GLASS_AS_STORED!r}, got {glass_as!r}")
    path = contract.frame_dir(dataset_dir, index) / contract.GBUFFER_FILE
    wanted = channels or contract.channel_names(contract.gbuffer_groups(len(manifest["glass"])))
    if contract.glass_layout(manifest) != contract.GLASS_LAYOUT_PEELS:
        return read_exr(path, wanted)
    stored = read_exr(path)
    shapes = sorted({array.shape for array in stored.values()})
    if len(shapes) > 1:  # a damaged header can give channels their own sampling
        sizes = ", ".join("x".join(map(str, shape)) for shape in shapes[:3])
        raise SsnrbError(f"{path}: channels of {len(shapes)} different sizes ({sizes}); re-export the frame")
    _check_finite(path, stored)
    peels = glass_peels.peel_count(stored)
    flat = [name for name in wanted if not name.startswith("glass")]
    missing = [name for name in flat + glass_peels.peel_channel_names(peels) if name not in stored]
    if missing:
        raise SsnrbError(f"{path}: missing channel(s) {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}; "
                         "it was written by another exporter version")
    slots = [glass["slot"] for glass in manifest["glass"]]
    if glass_as == GLASS_AS_STORED:
        glass_peels.checked_slots(stored, slots, str(path))
        return {**{name: stored[name] for name in flat},
                **{name: stored[name] for name in glass_peels.peel_channel_names(peels)}}
    unpacked = glass_peels.unpack(stored, slots, str(path))
    return {name: unpacked[name] for name in wanted}


def stored_peel_count(dataset_dir: os.PathLike | str, index: int) -> int:
    """How many depth peels frame ``index``'s G-buffer file holds (0 for per-object layers), from its header alone."""
    return glass_peels.peel_count(channel_names(contract.frame_dir(dataset_dir, index) / contract.GBUFFER_FILE))


def _read_glass_mesh(path: Path, glass_count: int) -> np.ndarray:
    try:
        mesh = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise SsnrbError(f"{path}: not a readable array ({error}); re-export the frame") from error
    if mesh.ndim != 4 or mesh.shape[0] != glass_count or mesh.shape[2:] != (6, 3) or not np.isfinite(mesh).all():
        raise SsnrbError(f"{path}: expected finite float32 ({glass_count}, T, 6, 3) glass triangles, got "
                         f"{mesh.dtype} {mesh.shape}; re-export the frame")
    return mesh.astype(np.float32)


def generator_inputs(frame: dict[str, np.ndarray], glass_count: int, bounds: SceneBounds) -> dict[str, np.ndarray]:
    """What B and the lookup need (numpy, channels first), from named channels + camera.

    Needs only the opaque.{position, normal, albedo, roughness, coverage}, glass{i}.* (or the depth peels
    peel{k}.*), screen.albedo.* channels and the camera, so a rasterised (EEVEE) frame serves as well
    as an exported one: opaque (C,H,W), glass (L,Cg,H,W), glass_mask (1,H,W),
    screen (3,kH,kW; None for a frame without screen channels, as the preview's), V, P (4,4);
    glass_mesh (L,T,6,3) where the frame has it (the prior traces inside those objects). A frame of peels
    gives them as ``glass`` (K,Cg,H,W), each peel's object as ``glass_slot`` (K,H,W; -1 where a peel is empty) and
    ``glass_objects`` = ``glass_count``: what the prior reads, and image_space/glass_slots.per_object unpacks.
    To feed a trained B, pass its own box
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

    # a frame whose glass layers are depth peels (formats/glass_peels.py: the preview's, at any number of objects)
    # gives its peels as the glass layers and each peel's object as glass_slot
    packed = glass_peels.holds_peels(frame)
    prefixes = ([f"peel{k}." for k in range(max(glass_peels.peel_count(frame), 1))] if packed else
                [f"glass{slot}." for slot in range(glass_count)])
    glass = np.zeros((len(prefixes), sum(size for _, size in GLASS_INPUT_LAYOUT), height, width), np.float32)
    for layer, prefix in enumerate(prefixes):
        if prefix + "coverage" not in frame:  # no glass in view
            continue
        coverage = frame[prefix + "coverage"][None]
        glass[layer] = np.concatenate([
            bounds.normalise(_stack(frame, {prefix + "front.position": contract.XYZ})) * coverage,
            _stack(frame, {prefix + "front.normal": contract.XYZ}),
            bounds.normalise(_stack(frame, {prefix + "back.position": contract.XYZ})) * coverage,
            _stack(frame, {prefix + "back.normal": contract.XYZ}),
            (frame[prefix + "ior"][None] - 1.0) * coverage,  # vacuum reads 0, glass ~0.5
            coverage,
            view_direction * coverage,
        ])
    glass_mask = (glass[:, layout_slice(GLASS_INPUT_LAYOUT, "coverage")].max(axis=0) > 0.5).astype(np.float32)
    mesh = {GLASS_MESH_KEY: np.asarray(frame[GLASS_MESH_KEY], np.float32)} if GLASS_MESH_KEY in frame else {}
    if packed:
        mesh["glass_slot"] = np.stack([np.rint(frame[prefix + glass_peels.SLOT_CHANNEL]).astype(np.int64) - 1
                                       if prefix + "coverage" in frame else np.full((height, width), -1, np.int64)
                                       for prefix in prefixes])
        mesh["glass_objects"] = glass_count
    return {
        "opaque": opaque,
        "glass": glass,
        "glass_mask": glass_mask,
        "screen": _stack(frame, contract.SCREEN_GROUPS).astype(np.float16)  # the EXR holds half anyway
        if all(name in frame for name in contract.channel_names(contract.SCREEN_GROUPS)) else None,
        "V": view.astype(np.float32),
        "P": projection.astype(np.float32),
        **mesh,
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
    """Inputs and targets of one exported frame, from ``load_frame``'s named arrays; ``glass_mesh`` always, one
    zero row per slot (no triangle) where the frame has none (a zero-size array would not memory-map)."""
    arrays = {**generator_inputs(frame, glass_count, bounds), **refraction_targets(frame)}
    arrays.setdefault(GLASS_MESH_KEY, np.zeros((glass_count, 1, 6, 3), np.float32))
    return arrays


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


