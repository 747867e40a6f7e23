"""Rays inside a glass object traced against its own triangles: where they leave after total internal reflections.

The screen-space prior sees one front and one back surface per glass layer. A faceted gem at
IOR 2.4 has neither a single back surface nor a short path: most of its rays reflect several
times inside before they leave, which no G-buffer holds. Where the bake knows the object's
triangles (the ``glass_mesh`` array, formats/frames.py: world-space corners and shading normals
per triangle, for objects of at most MESH_TRIANGLE_LIMIT triangles), a ray that has entered the
glass is traced against them, as real-time gem shaders do: nearest hit, the interpolated shading
normal there, Snell out to air, or a mirror reflection under total internal reflection, up to
``reflections`` times. Each triangle's plane and barycentric coordinates are linear functions of
the point (two matrix products per ray batch), in float32. A small object's rays are tested against
all its triangles at once; a larger one's (over BRUTE_FORCE_TRIANGLES: a bunny, a fine sphere) only
against the triangles of the leaf boxes they pass through, found level by level down a hierarchy of
boxes over the triangles in Morton order (the same answers, ties to the lowest triangle index). A ray
inside meets only triangles it leaves through (a closed mesh's winding faces out, Blender's and
Cycles' convention; a leaf whose cone of normals cannot face along the ray is skipped), never the
one it last left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vectors import cross as _cross, dot as _dot, normalise as _normalise, refract

_F32 = np.float32
# objects with more triangles stay screen-space: their triangles are not exported
MESH_TRIANGLE_LIMIT = 65536
# the most bytes of a frame's (L, T, 6, 3) float32 triangle array, padded to its longest object: above it the
# largest objects stay screen-space (one large object beside many small ones would pad them all to its length)
MESH_ARRAY_BYTES = 1 << 26
# up to this many triangles every ray is tested against every triangle; above it, against those in the leaf boxes it
# passes through, found down a hierarchy of boxes over the triangles in Morton order
BRUTE_FORCE_TRIANGLES = 512
LEAF_TRIANGLES = 8  # triangles per leaf box
CHILD_BOXES = 8  # boxes per box of the level above
TOP_BOXES = 64  # the most boxes of the top level, which every ray is tested against
# rays x triangles per batch of the hit test (its arrays stay in cache: 2^19 measured faster than 2^21 or 2^22)
_PAIRS_PER_BATCH = 1 << 19
_RAYS_PER_BOX_BATCH = 4096  # rays whose boxes and leaf triangles are tested together


def mesh_triangles(mesh: np.ndarray) -> np.ndarray:
    """The rows of a (T, 6, 3) glass mesh that are triangles (the array is zero-padded to its layer's longest)."""
    corners = mesh[:, 0:3]
    area = np.abs(_cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])).sum(-1)
    return mesh[area > 0]


@dataclass(frozen=True)
class Boxes:
    """A mesh's triangles in Morton order, LEAF_TRIANGLES to a leaf, under a hierarchy of bounding boxes (from the
    HitTable's centre, padded a little, so a box test never misses a triangle the exact test hits): each level's
    boxes are CHILD_BOXES to a box of the level above, up to at most TOP_BOXES; padding boxes are empty (NaN)."""
    coefficients: np.ndarray  # (leaves, 4, 3 * LEAF_TRIANGLES) float32: the at_point columns of each leaf's triangles
    triangle: np.ndarray  # (leaves, LEAF_TRIANGLES) int64: the mesh's triangle index, -1 for padding
    top: tuple  # (low, high): x, y, z arrays (top boxes,) float32
    levels: tuple  # below the top, down to the leaves: (low, high) of x, y, z arrays (boxes above, CHILD_BOXES)
    cone_axis: np.ndarray  # (leaves, 3) float32: the mean of the leaf's triangles' normals (their winding's), unit
    cone_limit: np.ndarray  # (leaves,) float32: a ray can leave through the leaf only if axis . d exceeds it


@dataclass(frozen=True)
class HitTable:
    """nearest_hit's view of a mesh, made once per object: every triangle's plane and barycentric coordinates as
    linear functions of the point, and the centre they are taken from; above BRUTE_FORCE_TRIANGLES also boxes."""
    at_point: np.ndarray  # (4, 3T) float32: against (x, y, z, 1), t's numerator, then u and v
    centre: np.ndarray  # (3,) float64
    triangles: int
    boxes: Boxes | None = None


def _morton(points: np.ndarray) -> np.ndarray:
    """30-bit Morton codes of (N, 3) points in their bounding box: nearby points get nearby codes."""
    low, high = points.min(0), points.max(0)
    cells = np.clip(((points - low) / np.maximum(high - low, 1e-30) * 1023).astype(np.int64), 0, 1023)
    code = np.zeros(len(points), np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def _boxes(mesh64: np.ndarray, centre: np.ndarray, at_point: np.ndarray, real: np.ndarray) -> Boxes:
    ids = np.flatnonzero(real)
    ids = ids[np.argsort(_morton((mesh64[ids, 0:3] - centre).mean(1)), kind="stable")]
    leaves = -(-len(ids) // LEAF_TRIANGLES)
    per_level = [leaves]
    while per_level[-1] > TOP_BOXES:
        per_level.append(-(-per_level[-1] // CHILD_BOXES))
    slots = per_level[-1] * CHILD_BOXES ** (len(per_level) - 1)  # leaves, padded to whole boxes at every level
    triangle = np.full(slots * LEAF_TRIANGLES, -1, np.int64)
    triangle[:len(ids)] = ids
    triangle = triangle.reshape(slots, LEAF_TRIANGLES)
    count, columns, present = mesh64.shape[0], np.maximum(triangle, 0), triangle >= 0
    coefficients = np.stack([at_point[:, part * count + columns] for part in range(3)], axis=2)  # (4, L, 3, LEAF)
    coefficients = np.where(present[None, :, None], coefficients, _F32(0.0))  # padding: n . d = 0, never hit
    coefficients = np.ascontiguousarray(coefficients.transpose(1, 0, 2, 3).reshape(slots, 4, 3 * LEAF_TRIANGLES))
    corners = np.where(present[..., None, None], mesh64[columns, 0:3] - centre, np.nan)  # (L, LEAF, 3, 3)
    filled = present.any(1)
    low = np.full((slots, 3), np.inf)
    high = np.full((slots, 3), -np.inf)  # low above high: an empty box
    low[filled] = np.nanmin(corners[filled], axis=(1, 2))
    high[filled] = np.nanmax(corners[filled], axis=(1, 2))
    pad = 1e-5 * float(np.abs(np.r_[low[filled].ravel(), high[filled].ravel()]).max() + 1e-30)
    low[filled] -= pad
    high[filled] += pad
    # each leaf's cone of normals: axis a, half-angle h; some n . d > 0 only where a . d > cos(90 deg + h) = -sin h
    normal = np.cross(mesh64[columns, 1] - mesh64[columns, 0], mesh64[columns, 2] - mesh64[columns, 0])
    normal = np.where(present[..., None], normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-300), 0)
    axis = normal.sum(1)
    axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-300)
    cosine = np.where(present, (normal * axis[:, None]).sum(-1), 1.0).min(1)
    wide = ~filled | (cosine <= 1e-3)  # a half-angle of 90 degrees or more (or nothing to cull): never culled
    limit = np.where(wide, -2.0, -np.sqrt(np.maximum(1.0 - cosine ** 2, 0.0)) - 1e-4)

    def stored(low, high):  # per axis, float32; an empty box as NaN, which fails every slab test
        empty = (low > high).any(-1, keepdims=True)
        return tuple(tuple(np.ascontiguousarray(np.where(empty, np.nan, box)[..., axis], _F32) for axis in range(3))
                     for box in (low, high))

    levels = []
    while len(low) > per_level[-1]:
        low, high = low.reshape(-1, CHILD_BOXES, 3), high.reshape(-1, CHILD_BOXES, 3)
        levels.append(stored(low, high))
        low, high = low.min(1), high.max(1)
    return Boxes(coefficients, triangle, stored(low, high), tuple(reversed(levels)), axis.astype(_F32),
                 limit.astype(_F32))


def hit_table(mesh: np.ndarray) -> HitTable:
    """The HitTable of a (T, 6, 3) mesh (n . p = c, u = a . p + a0, v = b . p + b0: the dual basis of each
    triangle's edges, in float64, then float32 from the mesh's centre, where float32 keeps its digits)."""
    mesh64 = np.asarray(mesh, np.float64)
    e1, e2 = mesh64[:, 1] - mesh64[:, 0], mesh64[:, 2] - mesh64[:, 0]
    normal = np.cross(e1, e2)
    real = (normal != 0).any(-1)  # padding rows (zeros) are never hit and move no centre
    centre = mesh64[real, 0:3].reshape(-1, 3).mean(0) if real.any() else np.zeros(3)
    v0 = mesh64[:, 0] - centre
    area2 = np.maximum((normal * normal).sum(-1), 1e-300)[:, None]
    dual_u, dual_v = np.cross(e2, normal) / area2, np.cross(normal, e1) / area2
    # (4, 3T): against (x, y, z, 1), every triangle's plane offset minus its normal (the numerator of t), then u and v
    at_point = np.concatenate([
        np.concatenate([-normal, dual_u, dual_v]).T,
        np.concatenate([(normal * v0).sum(-1), -(dual_u * v0).sum(-1), -(dual_v * v0).sum(-1)])[None]]).astype(_F32)
    boxes = _boxes(mesh64, centre, at_point, real) if real.sum() > BRUTE_FORCE_TRIANGLES else None
    return HitTable(at_point, centre, len(mesh64), boxes)


def nearest_hit(mesh: "np.ndarray | HitTable", origin: np.ndarray, direction: np.ndarray, skip: np.ndarray,
                t_min: float, leaving: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First triangle of ``mesh`` (T, 6, 3, or its hit_table) along each ray (M, 3) beyond ``t_min``, never triangle
    ``skip`` (M,; -1 for none); ``leaving``: only triangles the ray leaves through (their winding's normal along the
    ray, as on the inside of a closed mesh), so a start point a little outside the surface does not hit it from
    outside. -> (t (M,; inf where none), triangle (M,), barycentric u, v).

    Along a ray o + t d every triangle's plane and barycentric coordinates (the HitTable) are a dot product with o
    (with the offsets, as (x, y, z, 1)) and with d: two matrix products per batch of rays against every triangle,
    then a few operations per ray-triangle pair."""
    table = mesh if isinstance(mesh, HitTable) else hit_table(mesh)
    at_point, centre, triangles = table.at_point, table.centre, table.triangles
    origin = np.asarray(origin, np.float64) - centre
    origin = np.concatenate([origin, np.ones((len(origin), 1))], axis=1).astype(_F32)  # (M, 4): x, y, z, 1
    direction = np.concatenate([np.asarray(direction, _F32), np.zeros((len(origin), 1), _F32)], axis=1)
    count = len(origin)
    best_t = np.full(count, np.inf, _F32)
    best = np.full(count, -1, np.int64)
    best_u, best_v = np.zeros(count, _F32), np.zeros(count, _F32)
    if table.boxes is not None:
        for start in range(0, count, _RAYS_PER_BOX_BATCH):
            part = slice(start, start + _RAYS_PER_BOX_BATCH)
            best_t[part], best[part], best_u[part], best_v[part] = _nearest_in_boxes(
                table.boxes, origin[part], direction[part], skip[part], t_min, leaving)
        return best_t, best, best_u, best_v
    rows = max(1, _PAIRS_PER_BATCH // max(triangles, 1))
    triangle_ids = np.arange(triangles)
    for start in range(0, count, rows):
        part = slice(start, start + rows)
        # (m, 3, T): t's numerator, u and v at the ray's origin; n . d and u's and v's change along the ray
        at_origin = (origin[part] @ at_point).reshape(-1, 3, triangles)
        along = (direction[part] @ at_point).reshape(-1, 3, triangles)
        n_d = -along[:, 0]
        # n . d > 0 where the ray leaves through the triangle (its winding's normal along the ray)
        usable = (n_d > _F32(1e-12)) if leaving else (np.abs(n_d) > _F32(1e-12))
        t = np.divide(at_origin[:, 0], np.where(usable, n_d, _F32(1.0)))
        u = np.multiply(t, along[:, 1])
        u += at_origin[:, 1]
        v = np.multiply(t, along[:, 2])
        v += at_origin[:, 2]
        hit = usable & (np.minimum(u, v) >= 0) & (u + v <= 1) & (t > t_min)
        hit &= triangle_ids[None] != skip[part, None]
        t = np.where(hit, t, _F32(np.inf))
        nearest = t.argmin(1)
        rays = np.arange(len(nearest))
        best_t[part], best[part] = t[rays, nearest], np.where(np.isfinite(t[rays, nearest]), nearest, -1)
        best_u[part], best_v[part] = u[rays, nearest], v[rays, nearest]
    return best_t, best, best_u, best_v


def _through_boxes(low, high, origin, inverse, t_min) -> np.ndarray:
    """Whether each ray passes through each box beyond ``t_min`` (the slab test): ``low``, ``high``, ``origin`` and
    ``inverse`` (the direction's inverse) each three arrays, one per axis, that broadcast against each other (the
    axes apart: numpy is slow over a short last axis)."""
    near, far = None, None
    for axis in range(3):
        t1 = (low[axis] - origin[axis]) * inverse[axis]
        t2 = (high[axis] - origin[axis]) * inverse[axis]
        low_t, high_t = np.minimum(t1, t2), np.maximum(t1, t2)
        near = low_t if near is None else np.maximum(near, low_t)
        far = high_t if far is None else np.minimum(far, high_t)
    return far >= np.maximum(near, _F32(t_min))


def _nearest_in_boxes(boxes: Boxes, origin: np.ndarray, direction: np.ndarray, skip: np.ndarray, t_min: float,
                      leaving: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """nearest_hit's answer for rays (M, 4 each: from the table's centre, as (x, y, z, 1) and (dx, dy, dz, 0)) against
    the triangles of the leaves whose boxes they pass through, found level by level down the boxes they pass
    through. The same per-triangle test as every triangle at once; of equal t the lowest triangle index, as there."""
    count = len(origin)
    d = direction[:, :3]
    safe = np.where(np.abs(d) < 1e-20, np.where(d < 0, _F32(-1e-20), _F32(1e-20)), d)
    inverse = [np.ascontiguousarray(1 / safe[:, axis], dtype=_F32) for axis in range(3)]
    point = [np.ascontiguousarray(origin[:, axis]) for axis in range(3)]
    low, high = boxes.top
    ray, node = np.nonzero(_through_boxes(low, high, [p[:, None] for p in point], [i[:, None] for i in inverse], t_min))
    for low, high in boxes.levels:  # each (ray, box) pair's children: the box's row of the level below
        inside = _through_boxes([axis[node] for axis in low], [axis[node] for axis in high],
                                [p[ray, None] for p in point], [i[ray, None] for i in inverse], t_min)
        pair, slot = np.nonzero(inside)
        ray, node = ray[pair], node[pair] * CHILD_BOXES + slot  # in ascending ray order
    leaf = node
    if leaving:  # only leaves with a triangle whose normal can point along the ray
        axis = boxes.cone_axis[leaf]
        keep = np.flatnonzero(axis[:, 0] * d[ray, 0] + axis[:, 1] * d[ray, 1] + axis[:, 2] * d[ray, 2]
                              > boxes.cone_limit[leaf])
        ray, leaf = ray[keep], leaf[keep]
    pair_t = np.full(len(ray), np.inf, _F32)
    pair_triangle = np.full(len(ray), -1, np.int64)
    pair_u, pair_v = np.zeros(len(ray), _F32), np.zeros(len(ray), _F32)
    batch = max(1, _PAIRS_PER_BATCH // (3 * LEAF_TRIANGLES))
    for start in range(0, len(ray), batch):
        part = slice(start, start + batch)
        r, coefficients = ray[part], boxes.coefficients[leaf[part]]  # (P, 4, 3 LEAF)
        at_origin = np.matmul(origin[r, None, :], coefficients)[:, 0].reshape(-1, 3, LEAF_TRIANGLES)
        along = np.matmul(direction[r, None, :], coefficients)[:, 0].reshape(-1, 3, LEAF_TRIANGLES)
        n_d = -along[:, 0]
        usable = (n_d > _F32(1e-12)) if leaving else (np.abs(n_d) > _F32(1e-12))
        t = np.divide(at_origin[:, 0], np.where(usable, n_d, _F32(1.0)))
        u = t * along[:, 1] + at_origin[:, 1]
        v = t * along[:, 2] + at_origin[:, 2]
        triangle = boxes.triangle[leaf[part]]
        hit = usable & (np.minimum(u, v) >= 0) & (u + v <= 1) & (t > t_min) & (triangle != skip[r, None])
        t = np.where(hit, t, _F32(np.inf))
        nearest_t = t.min(1)
        column = np.where(t == nearest_t[:, None], triangle, np.iinfo(np.int64).max).argmin(1)
        rows = np.arange(len(r))
        found = np.isfinite(nearest_t)
        pair_t[part] = nearest_t
        pair_triangle[part] = np.where(found, triangle[rows, column], -1)
        pair_u[part], pair_v[part] = u[rows, column], v[rows, column]
    best_t = np.full(count, np.inf, _F32)
    np.minimum.at(best_t, ray, pair_t)
    tied = np.isfinite(pair_t) & (pair_t == best_t[ray])
    best = np.full(count, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(best, ray[tied], pair_triangle[tied])
    best = np.where(np.isfinite(best_t), best, -1)
    won = tied & (pair_triangle == best[ray])
    best_u, best_v = np.zeros(count, _F32), np.zeros(count, _F32)
    best_u[ray[won]], best_v[ray[won]] = pair_u[won], pair_v[won]
    return best_t, best, best_u, best_v


def trace_inside(mesh: np.ndarray, origin: np.ndarray, direction: np.ndarray, ior: float, reflections: int,
                 scale: float, table: HitTable | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rays (M, 3) that have just entered the glass object ``mesh`` (T, 6, 3: corners, then their shading normals;
    zero padding rows are never hit, mesh_triangles drops them), followed to where they leave it.

    -> (exit point (M, 3), direction after refracting out (M, 3), left (M,) bool: False where the ray still
    reflects after ``reflections`` total internal reflections or finds no triangle (a mesh that is not
    closed); there the point is the last one reached), and the length of the first segment inside (M,).
    ``scale``: the scene's size, for the self-intersection offset. ``table``: the mesh's hit_table, where made already.
    """
    mesh = np.asarray(mesh, _F32)
    table = hit_table(mesh) if table is None else table
    origin, direction = np.asarray(origin, _F32).copy(), _normalise(np.asarray(direction, _F32)).copy()
    count = len(origin)
    leaving = direction.copy()
    left = np.zeros(count, bool)
    first_segment = np.zeros(count, _F32)
    skip = np.full(count, -1, np.int64)
    active = np.arange(count)
    t_min = _F32(1e-6 * scale)
    eta = _F32(ior)  # glass to air: n_in / n_out
    for bounce in range(reflections + 1):
        if not len(active) or not len(mesh):
            break
        t, triangle, u, v = nearest_hit(table, origin[active], direction[active], skip[active], t_min, leaving=True)
        found = np.isfinite(t)
        if bounce == 0:
            first_segment[active] = np.where(found, t, _F32(0.0))
        active, t, triangle, u, v = active[found], t[found], triangle[found], u[found], v[found]
        d = direction[active]
        point = origin[active] + t[:, None] * d
        corners = mesh[triangle]
        normal = _normalise((1 - u - v)[:, None] * corners[:, 3] + u[:, None] * corners[:, 4]
                            + v[:, None] * corners[:, 5])
        geometric = _cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # along the ray: leaving
        outward = np.where((_dot(normal, geometric) >= 0)[:, None], normal, -normal)
        refracted, tir = refract(d, -outward, np.full(len(d), eta))
        out = ~tir
        origin[active] = point
        leaving[active] = np.where(out[:, None], refracted, d)
        left[active] = out
        reflected = _normalise(d - 2 * _dot(d, outward)[:, None] * outward)
        direction[active] = np.where(out[:, None], d, reflected)
        skip[active] = triangle
        active = active[~out]
    return origin, leaving, left, first_segment
