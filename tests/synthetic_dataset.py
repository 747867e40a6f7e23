"""A dataset folder written by an analytic numpy scene, following formats/contract.py exactly.

Scene (Blender world, Z up): a textured ground square z = 0, |x|, |y| <= GROUND_HALF, with
a smooth three-channel pattern; one or more glass spheres above it; a perspective camera
orbiting the scene (V = inverse camera matrix, camera looking down -Z; P = OpenGL
perspective). Refraction is traced exactly with Snell's law through every sphere
interface, so target.position / valid / uv / albedo are exact, independent of ml/.

``beauty.exr`` (on by default) is a simple, exactly learnable stand-in for a path-traced
image, linear HDR: the ground is its albedo lit by an ambient term plus a soft spot light
(``ground_radiance``); a glass pixel shows Schlick-Fresnel-weighted sky reflection over
the transmitted radiance of its refraction target (sky where the refracted ray escapes);
pixels that miss everything show the sky.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ssnrb.formats import contract
from ssnrb.formats.exr import write_exr

GROUND_HALF = 2.5
OBJECT_TEXTURE_SIZE = 256
DEFAULT_SPHERES = ((0.0, 0.0, 0.75, 0.62, 1.5), (1.2, -0.9, 0.5, 0.35, 1.33))  # x, y, z, radius, IOR
LIGHT_DIRECTION = np.array([0.3, -0.4, 0.866]) / np.linalg.norm([0.3, -0.4, 0.866])
SKY_RADIANCE = np.array([0.55, 0.65, 0.9])
SPOT_CENTRE, SPOT_RADIUS, SPOT_POWER = np.array([0.4, -0.3]), 1.3, 2.2
GLASS_TRANSMITTANCE = 0.92


def ground_radiance(position: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """(..., 3) linear HDR radiance of the ground: ambient + a Gaussian spot (peaks above 1)."""
    distance2 = ((position[..., :2] - SPOT_CENTRE) ** 2).sum(-1)
    light = 0.35 + SPOT_POWER * np.exp(-distance2 / SPOT_RADIUS ** 2) * LIGHT_DIRECTION[2]
    return albedo * light[..., None]


def ground_albedo(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., 3) smooth pattern, periods 0.8-1.7 scene units (several pixels at 32x32)."""
    r = 0.5 + 0.4 * np.sin(2 * np.pi * x / 0.8) * np.sin(2 * np.pi * y / 0.8)
    g = 0.5 + 0.4 * np.cos(2 * np.pi * (x + y) / 1.1)
    b = 0.3 + 0.2 * np.sin(2 * np.pi * x / 1.7)
    return np.stack([r, g, b], axis=-1)


def ground_uv(x, y):
    return np.stack([(x + GROUND_HALF) / (2 * GROUND_HALF), (y + GROUND_HALF) / (2 * GROUND_HALF)], axis=-1)


# -- camera ---------------------------------------------------------------------------------

def look_at_view(eye, target) -> np.ndarray:
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    camera = np.eye(4)
    camera[:3, 0], camera[:3, 1], camera[:3, 2], camera[:3, 3] = right, up, -forward, eye
    return np.linalg.inv(camera)


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(fov_y / 2)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])


def pixel_rays(view, projection, height, width):
    """Origin (3,) and unit directions (H, W, 3) through pixel centres, computed independently of ml/."""
    camera = np.linalg.inv(view)
    fx, fy = projection[0, 0], projection[1, 1]
    cols = (np.arange(width) + 0.5) / width * 2 - 1
    rows = 1 - (np.arange(height) + 0.5) / height * 2
    x, y = np.meshgrid(cols / fx, rows / fy)
    local = np.stack([x, y, -np.ones_like(x)], axis=-1)
    directions = local @ camera[:3, :3].T
    return camera[:3, 3], directions / np.linalg.norm(directions, axis=-1, keepdims=True)


# -- ray tracing ------------------------------------------------------------------------------

def intersect_sphere(origins, directions, centre, radius):
    """Both roots (t_near, t_far) per ray, NaN where missed."""
    oc = origins - centre
    b = np.einsum("...i,...i", oc, directions)
    c = np.einsum("...i,...i", oc, oc) - radius ** 2
    disc = b * b - c
    root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return -b - root, -b + root


def intersect_ground(origins, directions):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origins[..., 2] / directions[..., 2]
    hit = origins + t[..., None] * directions
    inside = (np.abs(hit[..., 0]) <= GROUND_HALF) & (np.abs(hit[..., 1]) <= GROUND_HALF) & (t > 1e-6)
    return np.where(inside, t, np.nan)


def refract(directions, normals, eta):
    """Snell with normals facing the incoming ray; returns (new directions, total internal reflection)."""
    cos_i = -np.einsum("...i,...i", normals, directions)
    k = 1 - eta ** 2 * (1 - cos_i ** 2)
    tir = k < 0
    out = eta[..., None] * directions + (eta * cos_i - np.sqrt(np.maximum(k, 0)))[..., None] * normals
    return out / np.linalg.norm(out, axis=-1, keepdims=True), tir


def trace(origins, directions, spheres, max_interfaces=8):
    """Follow rays through glass spheres to the ground: (position (...,3), valid (...)) ."""
    shape = directions.shape[:-1]
    o = np.broadcast_to(origins, directions.shape).reshape(-1, 3).copy()
    d = directions.reshape(-1, 3).copy()
    position = np.zeros_like(d)
    valid = np.zeros(len(d), bool)
    active = np.ones(len(d), bool)
    for _ in range(max_interfaces + 1):
        if not active.any():
            break
        candidates = [intersect_ground(o, d)]
        for (x, y, z, radius, _ior) in spheres:
            t_near, t_far = intersect_sphere(o, d, np.array([x, y, z]), radius)
            t_near = np.where(t_near > 1e-6, t_near, np.nan)
            t_far = np.where(t_far > 1e-6, t_far, np.nan)
            candidates.append(np.fmin(t_near, t_far))
        stacked = np.stack(candidates, axis=-1)
        missed = np.all(np.isnan(stacked), axis=-1)
        nearest = np.argmin(np.where(np.isnan(stacked), np.inf, stacked), axis=-1)
        t = np.nanmin(np.where(missed[:, None], 0.0, stacked), axis=-1)
        hit = o + t[:, None] * d
        active &= ~missed  # escaped: stays invalid
        to_ground = active & (nearest == 0)
        position[to_ground] = hit[to_ground]
        valid[to_ground] = True
        active &= ~to_ground
        if not active.any():
            break
        centres = np.array([s[:3] for s in spheres])[np.maximum(nearest - 1, 0)]
        iors = np.array([s[4] for s in spheres])[np.maximum(nearest - 1, 0)]
        outward = (hit - centres) / np.linalg.norm(hit - centres, axis=-1, keepdims=True)
        entering = np.einsum("ij,ij->i", d, outward) < 0
        normals = np.where(entering[:, None], outward, -outward)
        eta = np.where(entering, 1.0 / iors, iors)
        new_d, tir = refract(d, normals, eta)
        active &= ~tir  # total internal reflection: invalid by the contract
        d = np.where(active[:, None], new_d, d)
        o = np.where(active[:, None], hit + 1e-6 * new_d, o)
    return position.reshape(shape + (3,)), valid.reshape(shape)


# -- one frame ------------------------------------------------------------------------------

def frame_state(base_seed: int, index: int, spheres=DEFAULT_SPHERES) -> dict:
    rng = np.random.default_rng(contract.frame_seed(base_seed, index))
    azimuth = math.radians(-60 + rng.uniform(-25, 25))
    elevation = math.radians(rng.uniform(35, 50))
    distance = rng.uniform(4.0, 5.0)
    target = np.array([0.0, 0.0, 0.4])
    eye = target + distance * np.array([math.cos(elevation) * math.cos(azimuth),
                                        math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    # one shared offset and a small own jitter: the spheres move but never overlap
    shift = rng.uniform(-0.3, 0.3, size=2)
    moved = [(x + shift[0] + rng.uniform(-0.08, 0.08), y + shift[1] + rng.uniform(-0.08, 0.08), z, r, ior)
             for x, y, z, r, ior in spheres]
    return {"eye": eye.tolist(), "target": target.tolist(), "spheres": moved}


def render_frame(state: dict, resolution: int, texture_scale: int, height: int | None = None) -> tuple[dict, dict, dict]:
    """(gbuffer channels, screen channels, frame.json, beauty channels) for one scene state, ``resolution``
    pixels wide and ``height`` (default: as many) high, the vertical field of view 45 degrees either way."""
    fov, near, far = math.radians(45.0), 0.1, 50.0
    h, w = (height or resolution), resolution
    view = look_at_view(state["eye"], state["target"])
    projection = perspective(fov, w / h, near, far)
    spheres = [tuple(s) for s in state["spheres"]]
    origin, directions = pixel_rays(view, projection, h, w)
    channels: dict[str, np.ndarray] = {}

    def put(group, suffixes, values):
        values = np.asarray(values, dtype=np.float64)
        values = values[..., None] if values.ndim == 2 else values
        for i, s in enumerate(suffixes):
            channels[f"{group}.{s}" if s else group] = values[..., i]

    # opaque G-buffer, glass removed
    t = intersect_ground(np.broadcast_to(origin, directions.shape), directions)
    covered = ~np.isnan(t)
    ground = np.where(covered[..., None], origin + np.nan_to_num(t)[..., None] * directions, 0.0)
    albedo = ground_albedo(ground[..., 0], ground[..., 1]) * covered[..., None]
    view_z = (np.concatenate([ground, np.ones((h, w, 1))], axis=-1) @ view.T)[..., 2]
    put("opaque.position", contract.XYZ, ground)
    put("opaque.normal", contract.XYZ, np.broadcast_to([0.0, 0.0, 1.0], (h, w, 3)) * covered[..., None])
    put("opaque.albedo", contract.RGB, albedo)
    put("opaque.roughness", ("",), 0.5 * covered)
    put("opaque.depth", ("",), -view_z * covered)
    put("opaque.uv", contract.UV, ground_uv(ground[..., 0], ground[..., 1]) * covered[..., None])
    put("opaque.object_index", ("",), covered.astype(float))
    put("opaque.coverage", ("",), covered.astype(float))
    put("direct", contract.RGB, albedo * max(LIGHT_DIRECTION[2], 0.0))

    # one glass layer per sphere: the camera ray's entry and exit points
    for slot, (x, y, z, radius, ior) in enumerate(spheres):
        centre = np.array([x, y, z])
        t_near, t_far = intersect_sphere(np.broadcast_to(origin, directions.shape), directions, centre, radius)
        hit = ~np.isnan(t_near) & (t_near > 0)
        front = origin + np.nan_to_num(t_near)[..., None] * directions
        back = origin + np.nan_to_num(t_far)[..., None] * directions
        mask = hit[..., None]
        put(f"glass{slot}.front.position", contract.XYZ, front * mask)
        put(f"glass{slot}.front.normal", contract.XYZ, (front - centre) / radius * mask)
        put(f"glass{slot}.back.position", contract.XYZ, back * mask)
        put(f"glass{slot}.back.normal", contract.XYZ, (back - centre) / radius * mask)
        put(f"glass{slot}.ior", ("",), ior * hit)
        put(f"glass{slot}.coverage", ("",), hit.astype(float))

    # refraction target
    position, valid = trace(origin, directions, spheres)
    mask = valid[..., None]
    put("target.position", contract.XYZ, position * mask)
    put("target.valid", ("",), valid.astype(float))
    put("target.uv", contract.UV, ground_uv(position[..., 0], position[..., 1]) * mask)
    put("target.object_index", ("",), valid.astype(float))
    put("target.albedo", contract.RGB, ground_albedo(position[..., 0], position[..., 1]) * mask)

    # beauty: a deterministic stand-in for the path-traced image
    opaque_radiance = np.where(covered[..., None], ground_radiance(ground, albedo), SKY_RADIANCE)
    target_radiance = np.where(mask, ground_radiance(position, ground_albedo(position[..., 0], position[..., 1])),
                               SKY_RADIANCE) * GLASS_TRANSMITTANCE
    beauty = opaque_radiance
    fresnel_sum = np.zeros((h, w))
    glass_any = np.zeros((h, w), bool)
    for slot, (x, y, z, radius, ior) in enumerate(spheres):
        hit = channels[f"glass{slot}.coverage"] > 0.5
        normal = np.stack([channels[f"glass{slot}.front.normal.{c}"] for c in contract.XYZ], axis=-1)
        cos = np.clip(-np.einsum("...i,...i", normal, directions), 0.0, 1.0)
        fresnel_sum += np.where(hit, 0.04 + 0.96 * (1.0 - cos) ** 5, 0.0)
        glass_any |= hit
    fresnel = np.clip(fresnel_sum, 0.0, 1.0)[..., None]
    beauty = np.where(glass_any[..., None], fresnel * SKY_RADIANCE + (1.0 - fresnel) * target_radiance, beauty)
    channels_beauty = {f"beauty.{c}": beauty[..., i] for i, c in enumerate(contract.RGB)}

    # screen texture: opaque albedo at k x the resolution
    origin_k, directions_k = pixel_rays(view, projection, h * texture_scale, w * texture_scale)
    t_k = intersect_ground(np.broadcast_to(origin_k, directions_k.shape), directions_k)
    covered_k = ~np.isnan(t_k)
    ground_k = origin_k + np.nan_to_num(t_k)[..., None] * directions_k
    screen_albedo = ground_albedo(ground_k[..., 0], ground_k[..., 1]) * covered_k[..., None]
    screen = {f"screen.albedo.{c}": screen_albedo[..., i] for i, c in enumerate(contract.RGB)}

    meta = {"camera": {"view": view.tolist(), "projection": projection.tolist(), "near": near, "far": far,
                       "type": "PERSP", "fov": fov, "aspect": w / h},
            "state": state}
    return channels, screen, meta, channels_beauty


def write_object_texture(path: Path) -> None:
    size = OBJECT_TEXTURE_SIZE
    u = (np.arange(size) + 0.5) / size
    v = 1 - (np.arange(size) + 0.5) / size  # row 0 is v = 1
    uu, vv = np.meshgrid(u, v)
    albedo = ground_albedo(uu * 2 * GROUND_HALF - GROUND_HALF, vv * 2 * GROUND_HALF - GROUND_HALF)
    write_exr(path, {f"albedo.{c}": albedo[..., i] for i, c in enumerate(contract.RGB)},
              full_precision=lambda name: False)


def write_synthetic_dataset(folder, frames: int = 20, resolution: int = 32, texture_scale: int = 4,
                            base_seed: int = 0, spheres=DEFAULT_SPHERES, beauty: bool = True) -> dict:
    """Write the dataset folder; returns its manifest."""
    folder = Path(folder)
    (folder / contract.FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    (folder / contract.OBJECT_TEXTURES_DIR).mkdir(exist_ok=True)
    texture_relative = f"{contract.OBJECT_TEXTURES_DIR}/ground.exr"
    write_object_texture(folder / texture_relative)
    parameters = {"spheres": [list(s) for s in spheres], "ground_half": GROUND_HALF, "resolution": resolution,
                  "texture_scale": texture_scale, "base_seed": base_seed}
    manifest = {
        "schema": contract.SCHEMA, "schema_version": contract.SCHEMA_VERSION,
        "scene": {"name": "synthetic spheres",
                  "content_hash": hashlib.sha256(json.dumps(parameters, sort_keys=True).encode()).hexdigest()[:16]},
        "blender_version": "none (analytic numpy scene)",
        "settings": {"resolution": resolution, "texture_scale": texture_scale, "spp": 1, "base_seed": base_seed,
                     "frames": frames, "beauty": bool(beauty)},
        "glass": [{"slot": i, "id": f"sphere{i}", "name": f"Sphere {i}", "ior": s[4]} for i, s in enumerate(spheres)],
        "opaque_objects": [{"index": 1, "id": "ground", "name": "Ground", "texture": texture_relative}],
        "bounds": {"min": [-GROUND_HALF, -GROUND_HALF, -0.05], "max": [GROUND_HALF, GROUND_HALF, 1.6]},
        "frames": {},
    }
    groups = contract.gbuffer_groups(len(spheres))
    for index in range(frames):
        state = frame_state(base_seed, index, spheres)
        channels, screen, meta, beauty_channels = render_frame(state, resolution, texture_scale)
        assert sorted(channels) == sorted(contract.channel_names(groups))
        # the contract: a frame folder appears by an atomic rename once complete
        staging = Path(tempfile.mkdtemp(prefix=".frame.", dir=folder / contract.FRAMES_DIR))
        write_exr(staging / contract.GBUFFER_FILE, channels, full_precision=contract.is_full_precision)
        write_exr(staging / contract.SCREEN_FILE, screen, full_precision=contract.is_full_precision)
        if beauty:
            write_exr(staging / contract.BEAUTY_FILE, beauty_channels)
        contract.atomic_write_json(staging / contract.FRAME_META_FILE, meta)
        os.replace(staging, contract.frame_dir(folder, index))
        manifest["frames"][str(index)] = {"seed": contract.frame_seed(base_seed, index), "status": "done"}
    contract.validate_manifest(manifest)
    contract.atomic_write_json(folder / contract.MANIFEST_NAME, manifest)
    return manifest


def store_glass_as_peels(folder) -> dict:
    """Rewrite a per-object dataset's G-buffer files with their glass layers as depth peels (formats/glass_peels.py),
    as the exporter now writes them, and mark its manifest so; returns the manifest."""
    from ssnrb.formats import glass_peels
    from ssnrb.formats.exr import read_exr
    from ssnrb.formats.frames import CAMERA_VIEW_KEY, load_frame

    folder = Path(folder)
    manifest = contract.read_manifest(folder)
    slots = [glass["slot"] for glass in manifest["glass"]]
    for index in contract.done_frames(manifest):
        view = load_frame(folder, index, manifest)[CAMERA_VIEW_KEY]
        path = contract.frame_dir(folder, index) / contract.GBUFFER_FILE
        write_exr(path, glass_peels.pack(read_exr(path), slots, view), contract.is_full_precision)
    manifest["glass_layout"] = contract.GLASS_LAYOUT_PEELS
    contract.atomic_write_json(folder / contract.MANIFEST_NAME, manifest)
    return manifest


# -- pytest fixtures (import them into a test module to use them) ----------------------------

import pytest  # noqa: E402  (only the fixtures need pytest; the writer above does not)


@pytest.fixture(scope="module")
def synthetic_dataset(tmp_path_factory) -> Path:
    """20 frames (16 train, 2 val, 2 test) at 32x32, k = 4, two glass spheres."""
    folder = tmp_path_factory.mktemp("synthetic") / "dataset"
    write_synthetic_dataset(folder)
    return folder
