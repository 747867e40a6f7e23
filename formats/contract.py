"""The dataset contract shared by the exporter (Blender side) and the readers (ml/).

Pure Python + numpy. One dataset is a folder:

    dataset.json                 manifest (schema below, versioned)
    frames/000042/gbuffer.exr    all data channels at the bake resolution (names below); the glass layers
                                 as depth peels (formats/glass_peels.py) where the manifest's
                                 "glass_layout" is "peels" (what the exporter writes), else one
                                 ``glass{slot}.*`` group per glass slot (datasets written before)
    frames/000042/screen.exr     screen texture: opaque albedo at k x the resolution
    frames/000042/beauty.exr     path-traced linear HDR image (absent with --no-beauty)
    frames/000042/frame.json     {"camera": {"view": 4x4, "projection": 4x4, "location", "near",
                                 "far", "type", "fov", "ortho_scale", "aspect"}, "state": ...,
                                 "seed", "frame_index", "render_seconds"}
    glass_meshes/<sha256>.npy    float32 (T, 6, 3): one glass object's triangles in world space (3 corners,
                                 then their shading normals) for the prior's mesh path, named by the sha256
                                 of its bytes: a frame's frame.json "glass_mesh" names one per glass slot (null
                                 for objects over image_space/mesh_trace.MESH_TRIANGLE_LIMIT triangles), so
                                 objects that do not move or deform are stored once, not once a frame;
                                 formats/frames.load_frame gives them as one (L, T, 6, 3) array, zero rows as
                                 padding. Frames written before hold that array as frames/000042/glass_mesh.npy.
    object_textures/object_001.exr   albedo.{r,g,b} in UV space (row 0 at v = 1) per opaque
                                 object with UVs; manifest "opaque_objects" lists
                                 {index, name, texture or null} for indices 1..N in order;
                                 manifest "roles" (optional, informative) maps object name to
                                 {role, auto, found_by}: the role used and whether role Auto chose it

A frame folder appears by an atomic rename once all its files are written, so a frame
is done exactly when ``frame.json`` exists in its final folder.

Conventions (tested in tests/test_export_roundtrip.py):
- world space is Blender's (Z up); positions in scene units;
- V maps world to view (camera looks down -Z, Y up), P maps view to clip (OpenGL);
- NDC = clip.xy / clip.w, x right and y up, both in [-1, 1] over the image;
- image arrays have row 0 at the TOP; pixel (row r, column c) has its centre at
  NDC x = (c + 0.5) / W * 2 - 1, y = 1 - (r + 0.5) / H * 2;
- normals are unit length and point out of the surface (also on glass back faces);
- ``target.valid`` is 1 where the refracted path reached an opaque surface, 0 where it
  escaped, met more total internal reflections than the manifest's ``settings.tir_reflections``
  (absent: 0; at each one allowed it mirrors and goes on inside the glass), or exceeded the bounce
  limit;
- object index 0 is the background, opaque objects are numbered from 1 (manifest).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

from ..errors import SsnrbError

SCHEMA = "ssnrb.dataset"
SCHEMA_VERSION = 1
MANIFEST_NAME = "dataset.json"
FRAMES_DIR = "frames"
GBUFFER_FILE = "gbuffer.exr"
SCREEN_FILE = "screen.exr"
BEAUTY_FILE = "beauty.exr"
REFERENCE_FILE = "reference.exr"  # test frames only: the beauty at reference quality, what evaluate scores against
FRAME_META_FILE = "frame.json"
GLASS_MESH_FILE = "glass_mesh.npy"  # written before 2026-12-25; frames now name their objects' triangles in frame.json
GLASS_MESHES_DIR = "glass_meshes"  # one file per distinct glass object's triangles, named by their content
GLASS_MESH_META = "glass_mesh"  # frame.json: per glass slot the GLASS_MESHES_DIR file of its triangles, or null
OBJECT_TEXTURES_DIR = "object_textures"

XYZ = ("x", "y", "z")
RGB = ("r", "g", "b")
UV = ("u", "v")

# channel group -> component suffixes ("" for a single channel)
OPAQUE_GROUPS = {
    "opaque.position": XYZ,
    "opaque.normal": XYZ,
    "opaque.albedo": RGB,
    "opaque.roughness": ("",),
    "opaque.depth": ("",),
    "opaque.uv": UV,
    "opaque.object_index": ("",),
    "opaque.coverage": ("",),
    "direct": RGB,
}
GLASS_GROUP_SUFFIXES = {
    "front.position": XYZ,
    "front.normal": XYZ,
    "back.position": XYZ,
    "back.normal": XYZ,
    "ior": ("",),
    "coverage": ("",),
}
TARGET_GROUPS = {
    "target.position": XYZ,
    "target.valid": ("",),
    "target.uv": UV,
    "target.object_index": ("",),
    "target.albedo": RGB,
}
SCREEN_GROUPS = {"screen.albedo": RGB}
BEAUTY_GROUPS = {"beauty": RGB}
REFERENCE_GROUPS = {"reference": RGB}
REFERENCE_SPLIT = "test"

# Stored as float32 (coordinates must survive the round trip); colours and normals are half.
FULL_PRECISION_MARKERS = ("position", "depth", ".uv", "object_index", "valid", "glass_slot")

SPLIT_OF_REMAINDER = {8: "val", 9: "test"}  # frame index % 10; the rest is train
GLASS_LAYOUT_PEELS = "peels"  # manifest "glass_layout": the G-buffer holds the glass layers as depth peels
GLASS_LAYOUT_OBJECTS = "objects"  # one glass{slot}.* group per slot: a manifest without "glass_layout"


def glass_layout(manifest: dict) -> str:
    """How the dataset's G-buffer files hold the glass layers (GLASS_LAYOUT_PEELS or GLASS_LAYOUT_OBJECTS)."""
    return manifest.get("glass_layout", GLASS_LAYOUT_OBJECTS)


def channel_names(groups: dict[str, tuple[str, ...]]) -> list[str]:
    return [f"{group}.{s}" if s else group for group, suffixes in groups.items() for s in suffixes]


def glass_groups(slot: int) -> dict[str, tuple[str, ...]]:
    return {f"glass{slot}.{name}": suffixes for name, suffixes in GLASS_GROUP_SUFFIXES.items()}


def gbuffer_groups(glass_count: int) -> dict[str, tuple[str, ...]]:
    groups = dict(OPAQUE_GROUPS)
    for slot in range(glass_count):
        groups.update(glass_groups(slot))
    groups.update(TARGET_GROUPS)
    return groups


def is_full_precision(channel: str) -> bool:
    return channel.startswith("target.") or any(marker in channel for marker in FULL_PRECISION_MARKERS)


def split_of(frame_index: int) -> str:
    return SPLIT_OF_REMAINDER.get(frame_index % 10, "train")


def frame_dir_name(frame_index: int) -> str:
    return f"{frame_index:06d}"


def frame_dir(dataset: os.PathLike | str, frame_index: int) -> Path:
    return Path(dataset) / FRAMES_DIR / frame_dir_name(frame_index)


def frame_seed(base_seed: int, frame_index: int) -> int:
    """A per-frame seed that depends on (base seed, index) only: shards agree with full runs."""
    import numpy as np

    return int(np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, int(frame_index)]).generate_state(1)[0])


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def readable_by_others(path: os.PathLike | str) -> None:
    """mkstemp creates files 0600; a dataset on a farm share must follow the user's umask."""
    os.chmod(path, 0o666 & ~_umask())


def atomic_write_text(path: os.PathLike | str, text: str) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    readable_by_others(tmp)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: os.PathLike | str, data) -> None:
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


REQUIRED_MANIFEST_KEYS = ("schema", "schema_version", "scene", "blender_version", "settings", "glass",
                          "opaque_objects", "bounds", "frames")
REQUIRED_SETTINGS = ("resolution", "texture_scale", "spp", "base_seed", "frames", "beauty")
# Positions are float32 and B divides by (max - min): a box beyond this is no scene, it is damage.
LARGEST_BOUND = 1e30


def _is_number(value) -> bool:
    """A finite real that fits a float (JSON integers can be arbitrarily long)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _is_frame_key(key: str) -> bool:
    # int() also takes " 1", "1_0" and other digits; two spellings of one frame would count it twice
    return key.isascii() and key.isdigit() and str(int(key)) == key


def validate_manifest(manifest, source: str = "dataset.json") -> dict:
    """Check a parsed manifest; raise SsnrbError naming the file and the problem."""
    if not isinstance(manifest, dict):
        raise SsnrbError(f"{source}: expected a JSON object at the top level")
    if manifest.get("schema") != SCHEMA:
        raise SsnrbError(f"{source}: not an SSNRB dataset manifest (schema {manifest.get('schema')!r})")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise SsnrbError(f"{source}: dataset schema version {version!r} is not the supported version "
                         f"{SCHEMA_VERSION}; re-export the dataset with this version of SSNRB")
    missing = [k for k in REQUIRED_MANIFEST_KEYS if k not in manifest]
    if missing:
        raise SsnrbError(f"{source}: manifest lacks {', '.join(missing)}")
    if not isinstance(manifest["scene"], dict) or not {"name", "content_hash"} <= set(manifest["scene"]):
        raise SsnrbError(f"{source}: scene must be {{name, content_hash, ...}}; re-export the dataset")
    settings = manifest["settings"]
    if not isinstance(settings, dict) or any(k not in settings for k in REQUIRED_SETTINGS):
        raise SsnrbError(f"{source}: settings must hold {', '.join(REQUIRED_SETTINGS)}")
    for key in ("resolution", "texture_scale", "frames"):
        if not isinstance(settings[key], int) or isinstance(settings[key], bool) or settings[key] < 1:
            raise SsnrbError(f"{source}: settings.{key} must be a positive integer, got {settings[key]!r}")
    glass = manifest["glass"]
    if not isinstance(glass, list) or not all(isinstance(g, dict) and {"slot", "id", "name", "ior"} <= set(g)
                                              for g in glass):
        raise SsnrbError(f"{source}: glass must be a list of {{slot, id, name, ior}}")
    if [g["slot"] for g in glass] != list(range(len(glass))):
        raise SsnrbError(f"{source}: glass slots must be 0..{len(glass) - 1} in order")
    for g in glass:
        if not _is_number(g["ior"]):
            raise SsnrbError(f"{source}: glass {g['name']!r} has IOR {g['ior']!r}; it must be a finite number")
    opaque = manifest["opaque_objects"]
    if not isinstance(opaque, list) or not all(isinstance(o, dict) and "index" in o
                                               and (o.get("texture") is None or isinstance(o["texture"], str))
                                               for o in opaque):
        raise SsnrbError(f"{source}: opaque_objects must be a list of {{index, name, texture: path or null}}")
    bounds = manifest["bounds"]
    try:
        lo, hi = [float(v) for v in bounds["min"]], [float(v) for v in bounds["max"]]
    except (TypeError, KeyError, ValueError, OverflowError):
        raise SsnrbError(f"{source}: bounds must be {{min: [x,y,z], max: [x,y,z]}}")
    if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi)):
        raise SsnrbError(f"{source}: bounds min must be below max in x, y and z")
    if not all(math.isfinite(v) and abs(v) <= LARGEST_BOUND for v in lo + hi):
        raise SsnrbError(f"{source}: bounds must be finite scene coordinates (within +-{LARGEST_BOUND:g}), "
                         f"got min {lo}, max {hi}; re-export the dataset")
    frames = manifest["frames"]
    if not isinstance(frames, dict) or not all(isinstance(v, dict) and "seed" in v and "status" in v
                                               for v in frames.values()):
        raise SsnrbError(f"{source}: frames must map frame index to {{seed, status}}")
    if not all(_is_frame_key(k) for k in frames):
        raise SsnrbError(f"{source}: frame keys must be frame numbers written as decimal digits (\"0\", \"1\", ...)")
    return manifest


def read_manifest(dataset: os.PathLike | str) -> dict:
    path = Path(dataset) / MANIFEST_NAME
    if not path.is_file():
        raise SsnrbError(f"{path} not found: {dataset} is not an SSNRB dataset folder (run `ssnrb export` first)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as error:  # bad JSON or UTF-8, a 5000-digit number, nesting too deep
        raise SsnrbError(f"{path} is not valid JSON ({str(error)[:200]}); delete it and re-run the export to "
                         f"rebuild it")
    return validate_manifest(manifest, str(path))


def done_frames(manifest: dict) -> list[int]:
    return sorted(int(k) for k, v in manifest["frames"].items() if v.get("status") == "done")


def frames_of_split(manifest: dict, split: str) -> list[int]:
    return [i for i in done_frames(manifest) if split_of(i) == split]
