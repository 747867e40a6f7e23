"""Rays inside a glass object traced against its own triangles: where they leave after total internal reflections.

The screen-space prior sees one front and one back surface per glass layer. A faceted gem at
IOR 2.4 has neither a single back surface nor a short path: most of its rays reflect several
times inside before they leave, which no G-buffer holds. Where the bake knows the object's
triangles (the ``glass_mesh`` array, formats/frames.py: world-space corners and shading normals
per triangle, for objects of at most MESH_TRIANGLE_LIMIT triangles), a ray that has entered the
glass is traced against them, as real-time gem shaders do: nearest hit, the interpolated shading
normal there, Snell out to air, or a mirror reflection under total internal reflection, up to
``reflections`` times. Möller–Trumbore over every triangle of the object at once (all rays of a
slice against all its triangles), in float32; a ray inside meets only triangles it leaves through (a
closed mesh's winding faces out, Blender's and Cycles' convention), never the one it last left.
"""

from __future__ import annotations

import numpy as np

from .vectors import cross as _cross, dot as _dot, normalise as _normalise, refract

_F32 = np.float32
# objects with more triangles stay screen-space: the test is rays x triangles, brute force
MESH_TRIANGLE_LIMIT = 2048
# rays x triangles per Möller–Trumbore batch
_PAIRS_PER_BATCH = 1 << 21


def mesh_triangles(mesh: np.ndarray) -> np.ndarray:
    """The rows of a (T, 6, 3) glass mesh that are triangles (the array is zero-padded to its layer's longest)."""
    corners = mesh[:, 0:3]
    area = np.abs(_cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])).sum(-1)
    return mesh[area > 0]


def nearest_hit(mesh: np.ndarray, origin: np.ndarray, direction: np.ndarray, skip: np.ndarray,
                t_min: float, leaving: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First triangle of ``mesh`` (T, 6, 3) along each ray (M, 3) beyond ``t_min``, never triangle ``skip`` (M,; -1
    for none); ``leaving``: only triangles the ray leaves through (their winding's normal along the ray, as on
    the inside of a closed mesh), so a start point a little outside the surface does not hit it from outside.
    -> (t (M,; inf where none), triangle (M,), barycentric u, v)."""
    v0, e1, e2 = mesh[:, 0], mesh[:, 1] - mesh[:, 0], mesh[:, 2] - mesh[:, 0]
    count = len(origin)
    best_t = np.full(count, np.inf, _F32)
    best = np.full(count, -1, np.int64)
    best_u, best_v = np.zeros(count, _F32), np.zeros(count, _F32)
    rows = max(1, _PAIRS_PER_BATCH // max(len(mesh), 1))
    triangle_ids = np.arange(len(mesh))
    for start in range(0, count, rows):
        part = slice(start, start + rows)
        d, o = direction[part, None], origin[part, None]
        p = _cross(d, e2[None])
        det = _dot(e1[None], p)
        # det = -direction . (e1 x e2): negative where the ray leaves through the triangle
        usable = (det < _F32(-1e-12)) if leaving else (np.abs(det) > _F32(1e-12))
        inverse = _F32(1.0) / np.where(usable, det, _F32(1.0))
        s = o - v0[None]
        u = _dot(s, p) * inverse
        q = _cross(s, e1[None])
        v = _dot(d, q) * inverse
        t = _dot(e2[None], q) * inverse
        hit = usable & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > t_min) & (triangle_ids[None] != skip[part, None])
        t = np.where(hit, t, _F32(np.inf))
        nearest = t.argmin(1)
        rays = np.arange(len(nearest))
        best_t[part], best[part] = t[rays, nearest], np.where(np.isfinite(t[rays, nearest]), nearest, -1)
        best_u[part], best_v[part] = u[rays, nearest], v[rays, nearest]
    return best_t, best, best_u, best_v


def trace_inside(mesh: np.ndarray, origin: np.ndarray, direction: np.ndarray, ior: float, reflections: int,
                 scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rays (M, 3) that have just entered the glass object ``mesh`` (T, 6, 3: corners, then their shading normals;
    zero padding rows are never hit, mesh_triangles drops them), followed to where they leave it.

    -> (exit point (M, 3), direction after refracting out (M, 3), left (M,) bool: False where the ray still
    reflects after ``reflections`` total internal reflections or finds no triangle (a mesh that is not
    closed); there the point is the last one reached), and the length of the first segment inside (M,).
    ``scale``: the scene's size, for the self-intersection offset.
    """
    mesh = np.asarray(mesh, _F32)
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
        t, triangle, u, v = nearest_hit(mesh, origin[active], direction[active], skip[active], t_min, leaving=True)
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
