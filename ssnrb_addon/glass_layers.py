"""An export frame's and a preview's glass layers ray-cast against the glass objects' own triangles.

A glass layer (formats/contract.py: per glass slot, the surface the camera ray enters and the first
back face after it, their positions and shading normals, the coverage and the IOR) is what Cycles'
Position and Normal passes hold at the pixel centres of a view layer that shows only that object
(render_modes.MODE_GLASS_BACK; EEVEE needs two, one per side). Every view layer costs the renderer a
scene sync and a pass, so a frame's cost grew with the number of glass objects. Here each object's
evaluated triangles get a BVH of Blender's own (mathutils.bvhtree), kept while the object cannot have
changed, and only the pixels inside the object's projected bounds cast rays: the cost follows the
glass's pixels, not its objects. The rays are the renderer's (pixel centres, from the near plane);
tests/test_render_layers.py holds the traced layers equal to Cycles' rendered ones.
"""

from __future__ import annotations

import gc
from contextlib import contextmanager

import bpy
import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

from ..formats import glass_peels
from ..formats.camera import ndc_to_pixel, pixel_rays, project_points
from .glass_mesh import world_triangles

# how far past a surface the ray goes on, relative to its distance from the camera: well above float32's
# precision of the hit, well below any glass's thickness
_RESUME_FRACTION = 1e-5
# surfaces one ray passes in search of the back face after its front (an open or self-overlapping mesh)
_MAX_SURFACES = 16
_BOX_CORNERS = np.array([[(i >> axis) & 1 for axis in range(3)] for i in range(8)], bool)
_CHANNELS = glass_peels.LAYER_CHANNELS


class GlassSurfaces:
    """The glass objects' world triangles and BVHs, frame by frame, and the glass layers cast on them.

    An object whose geometry cannot have changed since the last frame (a mesh without modifiers, shape keys
    or animated mesh data, at the same transform) keeps its triangles and BVH: still glass under an orbiting
    camera, the common case, costs its BVH once per export."""

    def __init__(self, scene, roles):
        self.scene, self.roles = scene, roles
        self._kept: dict[int, tuple] = {}  # slot -> (transform key or None, triangles, BVH or None)
        self.last_triangles: list[np.ndarray | None] = []  # those of the frame layers() cast last

    def triangles(self) -> list[np.ndarray | None]:
        """glass_mesh.world_triangles of every glass slot at the current frame."""
        depsgraph = bpy.context.evaluated_depsgraph_get()
        triangles = []
        for glass in self.roles.glass:
            obj = self.scene.objects[glass.name]
            key = _unchanging_geometry_key(obj.evaluated_get(depsgraph))
            kept = self._kept.get(glass.slot)
            if key is None or kept is None or kept[0] != key:
                kept = self._kept[glass.slot] = (key, world_triangles(obj, depsgraph), None)
            triangles.append(kept[1])
        return triangles

    def layers(self, camera: dict, width: int, height: int, sample_offset=(0.0, 0.0),
               as_peels: bool = False) -> dict[str, np.ndarray]:
        """Contract channels ``glass{slot}.*`` (H, W) float32 of every glass object at the current frame, seen by
        ``camera`` (apply_state.camera_record at width x height) through each pixel's centre moved by
        ``sample_offset`` (renderer_sample_offset); ``as_peels``: as depth peels instead (formats/glass_peels.py's
        ``peel{k}.*``), made from the hits without a layer per object (a preview of many glass objects at a large
        size)."""
        view, projection = np.asarray(camera["view"]), np.asarray(camera["projection"])
        origins, directions = pixel_rays(view, projection, height, width, sample_offset)
        eye = np.linalg.inv(view)[:3, 3] if projection[3, 3] == 0.0 else None  # perspective: one eye
        self.last_triangles = self.triangles()
        in_view = _pixels_in_view(self.last_triangles, view, projection, height, width)
        hits = []  # per object: (its pixels, _cast's hits there)
        with _collector_paused():
            for glass, pixels in zip(self.roles.glass, in_view):
                hits.append((pixels, _cast(self._tree(glass.slot), origins.reshape(-1, 3)[pixels],
                                           directions.reshape(-1, 3)[pixels], eye) if len(pixels) else
                             np.zeros((0, 4))))
        slots = [glass.slot for glass in self.roles.glass]
        rows = _layer_rows(slots, [glass.ior for glass in self.roles.glass], self.last_triangles, hits, origins,
                           directions)
        if as_peels:
            return glass_peels.pack_rows(*rows, view, (height, width))
        return _layers(slots, rows, height, width)

    def _tree(self, slot: int) -> BVHTree:
        key, triangles, tree = self._kept[slot]
        if tree is None:
            corners = triangles[:, :3].reshape(-1, 3)
            tree = BVHTree.FromPolygons(corners.tolist(), np.arange(len(corners)).reshape(-1, 3).tolist(),
                                        all_triangles=True)
            self._kept[slot] = (key, triangles, tree)
        return tree


def renderer_sample_offset(positions: np.ndarray, covered: np.ndarray, camera: dict) -> tuple[float, float]:
    """Where a renderer's one sample per pixel sits in its pixel, (columns, rows) from the centre: the median over
    the ``covered`` (H, W) pixels of their hit ``positions`` (H, W, 3; a data render's Position pass) projected
    back to the screen, 0 where too few are covered. Cycles' smallest box filter (0.01 px) and its sampler put the
    sample a few ten-thousandths of a pixel off the centre, the same in every pixel; glass layers cast through it
    meet what the refraction targets and the opaque G-buffer of the same render meet."""
    if covered.sum() < 16:
        return 0.0, 0.0
    height, width = covered.shape
    ndc, _ = project_points(np.asarray(camera["view"]), np.asarray(camera["projection"]), positions[covered])
    row, column = ndc_to_pixel(ndc, height, width)
    rows, columns = np.nonzero(covered)
    return (float(np.clip(np.median(column - columns - 0.5), -0.5, 0.5)),
            float(np.clip(np.median(row - rows - 0.5), -0.5, 0.5)))


@contextmanager
def _collector_paused():
    """Python's cycle collector off while the cast makes millions of short-lived floats and lists, none of them
    in a cycle: each of its passes would walk them all again."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _unchanging_geometry_key(evaluated) -> tuple | None:
    """The evaluated object's transform where nothing but the transform can change its triangles (no
    modifiers, shape keys or animated mesh data), else None."""
    original = evaluated.original
    if original.modifiers or original.data.shape_keys is not None or original.data.animation_data is not None:
        return None
    return tuple(value for row in evaluated.matrix_world for value in row)


def _pixels_in_view(triangles: list, view, projection, height: int, width: int) -> list[np.ndarray]:
    """Per object (its triangles or None) the flat indices of the pixels whose centres can see it: its bounding
    box's screen rectangle, a pixel wider each way, or every pixel when the box reaches behind the camera. Every
    object's box is projected in one call (a scene may hold dozens of small glass objects)."""
    present = [k for k, t in enumerate(triangles) if t is not None and len(t)]
    pixels = [np.zeros(0, np.int64) for _ in triangles]
    if not present:
        return pixels
    boxes = np.array([[t[:, :3].reshape(-1, 3).min(0), t[:, :3].reshape(-1, 3).max(0)]
                      for t in (triangles[k] for k in present)])  # (B, 2, 3)
    corners = np.where(_BOX_CORNERS[None], boxes[:, 1:2], boxes[:, 0:1])  # (B, 8, 3)
    ndc, w = project_points(view, projection, corners.reshape(-1, 3))
    row, column = (a.reshape(len(present), 8) for a in ndc_to_pixel(ndc, height, width))
    behind = (w.reshape(len(present), 8) <= 0).any(1)
    top, bottom = np.maximum(np.floor(row.min(1)) - 1, 0), np.minimum(np.ceil(row.max(1)) + 1, height)
    left, right = np.maximum(np.floor(column.min(1)) - 1, 0), np.minimum(np.ceil(column.max(1)) + 1, width)
    for k, object_index in enumerate(present):
        if behind[k]:
            pixels[object_index] = np.arange(height * width)
            continue
        rows = np.arange(int(top[k]), int(bottom[k]))
        columns = np.arange(int(left[k]), int(right[k]))
        pixels[object_index] = (rows[:, None] * width + columns[None, :]).ravel()
    return pixels


def _cast(tree: BVHTree, origins: np.ndarray, directions: np.ndarray, eye: np.ndarray | None = None) -> np.ndarray:
    """(M, 4) per ray: the distance from its origin to, and the triangle of, its entry (a front face: the first
    surface met, where it faces the ray), then of the first back face after it; inf and -1 where there is none.
    ``eye``: a perspective camera's position, where the rays start on its near plane: each is cast from there,
    and from its own origin only where a surface lies nearer than the plane. One Python loop over the rays
    (mathutils casts one at a time), kept to plain lists."""
    count = len(directions)
    front_t, front_index, back_t, back_index = [np.inf] * count, [-1] * count, [np.inf] * count, [-1] * count
    cast = tree.ray_cast
    if eye is not None:
        near = np.linalg.norm(origins - eye, axis=-1).tolist()
        eye = Vector(eye)
    origin_list = None if eye is not None else origins.tolist()
    for k, direction in enumerate(directions.tolist()):
        ray = Vector(direction)
        if eye is not None:
            location, normal, index, distance = cast(eye, ray)
            if location is None:
                continue
            distance -= near[k]
            if distance < 0.0:  # a surface before the near plane, which the renderer clips: from the plane on
                location, normal, index, distance = cast(Vector(origins[k]), ray)
        else:
            location, normal, index, distance = cast(Vector(origin_list[k]), ray)
        if location is None:
            continue
        if normal.dot(ray) >= 0.0:  # met a back face first: the eye is inside the glass
            back_t[k], back_index[k] = distance, index
            continue
        front_t[k], front_index[k] = distance, index
        travelled = distance
        for _ in range(_MAX_SURFACES - 1):  # on to the first surface the ray leaves through
            step = _RESUME_FRACTION * (1.0 + travelled)
            location, normal, index, distance = cast(location + ray * step, ray)
            if location is None:
                break
            travelled += step + distance
            if normal.dot(ray) >= 0.0:
                back_t[k], back_index[k] = travelled, index
                break
    return np.array([front_t, front_index, back_t, back_index], np.float64).T.reshape(count, 4)


def _shading_normals(triangles: np.ndarray, index: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The corner normals interpolated at ``points`` on triangles ``index``, as Cycles' smooth shading does
    (a flat face's three corners hold its face normal)."""
    a, b, c = (triangles[index, corner] for corner in range(3))
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    denominator = np.where(np.abs(d00 * d11 - d01 * d01) > 0, d00 * d11 - d01 * d01, 1.0)
    v = (d11 * d20 - d01 * d21) / denominator
    w = (d00 * d21 - d01 * d20) / denominator
    normals = ((1 - v - w)[:, None] * triangles[index, 3] + v[:, None] * triangles[index, 4]
               + w[:, None] * triangles[index, 5])
    return normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)


def _layer_rows(slots: list[int], iors: list[float], triangles: list, hits: list, origins: np.ndarray,
                directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every object's glass layer from _cast's hits on its pixels (``hits``: per object (pixels, hits)) of the
    (H, W, 3) rays, as rows: (slot (R,), flat pixel (R,), glass_peels.LAYER_CHANNELS values (R, C)), one row per
    object and pixel it was hit at; the hit points and shading normals of all objects in one pass."""
    flat_origins, flat_directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    pixel_count = flat_origins.shape[0]
    offsets = np.cumsum([0] + [0 if t is None else len(t) for t in triangles])
    meshes = [t for t in triangles if t is not None and len(t)]
    every_triangle = np.concatenate(meshes) if meshes else np.zeros((0, 6, 3))
    sides = {}
    for side, column in (("front", 0), ("back", 2)):
        found = [(k, pixels[np.isfinite(h[:, column])], h[np.isfinite(h[:, column])])
                 for k, (pixels, h) in enumerate(hits) if len(pixels)]
        found = [(k, where, h) for k, where, h in found if len(where)]
        if not found:
            continue
        layer = np.concatenate([np.full(len(where), k) for k, where, _ in found])
        where = np.concatenate([where for _, where, _ in found])
        t = np.concatenate([h[:, column] for _, _, h in found])
        triangle = np.concatenate([h[:, column + 1].astype(np.int64) + offsets[k] for k, _, h in found])
        points = flat_origins[where] + t[:, None] * flat_directions[where]
        sides[side] = (layer * pixel_count + where, points, _shading_normals(every_triangle, triangle, points))
    keys = np.unique(np.concatenate([key for key, _, _ in sides.values()])) if sides else np.zeros(0, np.int64)
    values = np.zeros((len(keys), len(_CHANNELS)), np.float32)
    for side, (key, points, normals) in sides.items():
        row = np.searchsorted(keys, key)
        first = _CHANNELS.index(f"{side}.position.x")
        values[row, first:first + 3] = points
        values[row, first + 3:first + 6] = normals
        if side == "front":
            values[row, _CHANNELS.index("coverage")] = 1.0
            values[row, _CHANNELS.index("ior")] = np.asarray(iors, np.float32)[key // pixel_count]
    layer, pixel = np.divmod(keys, pixel_count)
    return np.asarray(slots, np.int64)[layer], pixel, values


def _layers(slots: list[int], rows: tuple, height: int, width: int) -> dict[str, np.ndarray]:
    """The contract channels ``glass{slot}.*`` (H, W) of every slot of ``slots`` from _layer_rows' ``rows``."""
    slot, pixel, values = rows
    channels = np.zeros((len(slots), len(_CHANNELS), height * width), np.float32)
    index = np.searchsorted(np.asarray(slots), slot) if len(slot) else slot
    for c in range(len(_CHANNELS)):
        channels[index, c, pixel] = values[:, c]
    return {f"glass{s}.{name}": channels[k, c].reshape(height, width)
            for k, s in enumerate(slots) for c, name in enumerate(_CHANNELS)}
