"""Rays inside a glass object traced against its own triangles: where they leave after total internal reflections.

The screen-space prior sees one front and one back surface per glass layer. A faceted gem at
IOR 2.4 has neither a single back surface nor a short path: most of its rays reflect several
times inside before they leave, which no G-buffer holds. Where the bake knows the object's
triangles (the ``glass_mesh`` array, formats/frames.py: world-space corners and shading normals
per triangle, for objects of at most MESH_TRIANGLE_LIMIT triangles), a ray that has entered the
glass is traced against them, as real-time gem shaders do: nearest hit, the interpolated shading
normal there, Snell out to air, or a mirror reflection under total internal reflection, up to
``reflections`` times. Every triangle of the object at once (all rays of a slice against all its
triangles: each triangle's plane and barycentric coordinates as linear functions of the point, so two
matrix products per slice), in float32; a ray inside meets only triangles it leaves through (a
closed mesh's winding faces out, Blender's and Cycles' convention), never the one it last left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vectors import cross as _cross, dot as _dot, normalise as _normalise, refract

_F32 = np.float32
# objects with more triangles stay screen-space: the test is rays x triangles, brute force
MESH_TRIANGLE_LIMIT = 2048
# rays x triangles per batch of the hit test (its arrays stay in cache: 2^19 measured faster than 2^21 or 2^22)
_PAIRS_PER_BATCH = 1 << 19


def mesh_triangles(mesh: np.ndarray) -> np.ndarray:
    """The rows of a (T, 6, 3) glass mesh that are triangles (the array is zero-padded to its layer's longest)."""
    corners = mesh[:, 0:3]
    area = np.abs(_cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])).sum(-1)
    return mesh[area > 0]


@dataclass(frozen=True)
class HitTable:
    """nearest_hit's view of a mesh, made once per object: every triangle's plane and barycentric coordinates as
    linear functions of the point, and the centre they are taken from."""
    at_point: np.ndarray  # (4, 3T) float32: against (x, y, z, 1), t's numerator, then u and v
    centre: np.ndarray  # (3,) float64
    triangles: int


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
    return HitTable(at_point, centre, len(mesh64))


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
