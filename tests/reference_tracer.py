"""Independent reference for the refraction targets: a numpy ray tracer through glass.

What it computes, per camera ray: the world position of the first opaque point reached
after refracting through glass meshes, the way Cycles does with a sharp (roughness 0)
Refraction BSDF on every glass object:

- every glass interface is between air (n = 1) and the glass IOR; whether the ray enters
  or leaves is decided by the hit triangle's winding, exactly as Cycles' backfacing flag:
  the geometric normal ``Ng = normalize(cross(v1 - v0, v2 - v0))`` facing against the ray
  means entering (Snell eta = n1/n2 = 1/IOR), facing along it means leaving (eta = IOR);
- the normal used by Snell's law is the smooth shading normal (vertex normals
  interpolated with the barycentrics, normalised) on smooth meshes and ``Ng`` on flat
  ones, flipped together with ``Ng`` on back faces;
- at a total internal reflection the path reflects about the shading normal and goes on inside
  the glass (the targets' glass mirrors there), up to ``tir_reflections`` times (the export's
  setting; 0 by default, as a Refraction BSDF alone); one more ends the path as invalid, as do a shading normal that faces away from the incoming ray (Cycles'
  sharp microfacet sampler returns nothing when ``dot(N, wi) <= 0``), a ray that escapes to
  the world, and a path that would need more than ``max_interfaces`` refractions;
- the first opaque hit ends the path as valid.

Ray/triangle intersection is our own vectorised Moller-Trumbore in float64 (no embree,
no trimesh ray module), over every triangle of every mesh, with the nearest hit at
``t > t_eps``. Secondary rays start at the exact hit point and skip the triangle they
leave (as Cycles' ``ray.self.prim``); ``t_eps`` (1e-9 of the scene size) is the only
offset, and it removes the neighbouring triangle at an edge as well.

To keep 64x64 rays against thousands of triangles well under a second, triangles are
grouped into spatially coherent blocks (Morton order of the centroids) and blocks into
groups, each with an AABB; a ray is tested only against the triangles of the blocks
whose box it crosses inside groups whose box it crosses (a conservative cull: the
nearest hit is the same as brute force). Each ray visits its crossed blocks nearest box
first and skips boxes that start beyond its best hit so far. The brute-force path
(``accelerate=False``) tests every triangle and is kept for cross-checks.

Pure numpy + trimesh; no bpy and nothing from ssnrb.
"""

from __future__ import annotations

import numpy as np

# Termination reasons (``reason`` in the result of trace_refraction).
REASON_VALID = 0
REASON_ESCAPED = 1
REASON_TIR = 2
REASON_BOUNCE_LIMIT = 3
REASON_SHADING_NORMAL = 4  # smooth normal faces away from the incoming ray (Cycles kills it)

_BARY_TOL = 1e-12  # inclusive triangle edges: a ray through a shared edge/vertex hits


# --------------------------------------------------------------------------- helpers


def refract(direction, normal, eta):
    """Snell's law in vector form.

    ``direction``: unit incident directions (..., 3) (travelling towards the surface).
    ``normal``: unit normals (..., 3) on the incident side, i.e. ``dot(direction, normal) < 0``.
    ``eta``: n_incident / n_transmitted (1/IOR entering glass from air, IOR leaving it);
    scalar or broadcastable to (...).

    Returns the unit refracted directions (..., 3); rows with total internal reflection
    are NaN.
    """
    refracted, tir = _refract(np.asarray(direction, dtype=np.float64), np.asarray(normal, dtype=np.float64),
                              np.asarray(eta, dtype=np.float64))
    refracted = refracted.copy()
    refracted[tir] = np.nan
    return refracted


def _refract(d, n, eta):
    eta = np.asarray(eta, dtype=np.float64)
    cos_i = -np.sum(d * n, axis=-1)
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    tir = k < 0.0
    root = np.sqrt(np.maximum(k, 0.0))
    t = eta[..., None] * d + (eta * cos_i - root)[..., None] * n
    t = t / np.linalg.norm(t, axis=-1, keepdims=True)
    return t, tir


def slab_exit_offset(incidence_angle, thickness, ior):
    """Lateral displacement of a ray crossing a parallel slab in air.

    The distance, perpendicular to the ray, between the incident line and the (parallel)
    exit line: ``thickness * sin(theta - theta_r) / cos(theta_r)`` with
    ``sin(theta_r) = sin(theta) / ior``. Angles in radians.
    """
    theta = np.asarray(incidence_angle, dtype=np.float64)
    theta_r = np.arcsin(np.sin(theta) / ior)
    return thickness * np.sin(theta - theta_r) / np.cos(theta_r)


def camera_matrices(location, look_at, up, fov_y_radians, aspect, near, far):
    """OpenGL-style view and projection matrices (V, P), both 4x4 float64.

    V maps world to view space (camera at the origin looking down -Z, +Y up, +X right);
    P is the symmetric perspective projection (gluPerspective) with vertical field of
    view ``fov_y_radians`` and ``aspect`` = width / height, mapping z = -near to NDC -1
    and z = -far to NDC +1.
    """
    eye = np.asarray(location, dtype=np.float64)
    forward = np.asarray(look_at, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(right)
    if norm < 1e-12:
        raise ValueError("up is parallel to the viewing direction")
    right /= norm
    true_up = np.cross(right, forward)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, true_up, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    f = 1.0 / np.tan(0.5 * fov_y_radians)
    projection = np.zeros((4, 4))
    projection[0, 0] = f / aspect
    projection[1, 1] = f
    projection[2, 2] = (far + near) / (near - far)
    projection[2, 3] = 2.0 * far * near / (near - far)
    projection[3, 2] = -1.0
    return view, projection


# --------------------------------------------------------------------------- scene


def _normalise_glass_entry(entry):
    """(mesh, ior[, smooth[, vertex_normals]]) -> (mesh, ior, smooth, vertex_normals or None)."""
    if isinstance(entry, dict):
        return entry["mesh"], float(entry["ior"]), bool(entry.get("smooth", False)), entry.get("vertex_normals")
    entry = tuple(entry)
    if len(entry) == 2:
        return entry[0], float(entry[1]), False, None
    if len(entry) == 3:
        return entry[0], float(entry[1]), bool(entry[2]), None
    if len(entry) == 4:
        return entry[0], float(entry[1]), bool(entry[2]), entry[3]
    raise ValueError(f"glass entry must be (mesh, ior[, smooth[, vertex_normals]]), got {len(entry)} items")


def _morton_order(points):
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-300) * 1023.0).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


class Scene:
    """All triangles of all meshes, flattened, plus a two-level box hierarchy
    (Morton-ordered blocks of ``block_size`` triangles, groups of ``group_size`` blocks).

    ``glass_meshes``: list of ``(trimesh.Trimesh, ior)``, ``(mesh, ior, smooth)`` or
    ``(mesh, ior, smooth, normals)`` with explicit normals, (V, 3) per vertex or (F, 3, 3)
    per face corner (e.g. Blender's ``mesh.corner_normals``, in world space); meshes are in
    world space, smooth defaults to False (flat shading: the geometric normal). Smooth
    meshes without explicit normals use trimesh's angle-weighted ``vertex_normals``.
    ``opaque_meshes``: list of ``trimesh.Trimesh`` in world space.
    """

    def __init__(self, glass_meshes, opaque_meshes, block_size=16, group_size=16):
        v0s, e1s, e2s, ngs, corner_normals = [], [], [], [], []
        kinds, mesh_index, face_index, iors, smooths = [], [], [], [], []

        def add(mesh, kind, index, ior, smooth, vertex_normals):
            vertices = np.asarray(mesh.vertices, dtype=np.float64)
            faces = np.asarray(mesh.faces, dtype=np.int64)
            tri = vertices[faces]
            e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            ng = np.cross(e1, e2)
            length = np.linalg.norm(ng, axis=1, keepdims=True)
            keep = length[:, 0] > 0.0  # degenerate triangles can never be hit
            ng = ng / np.where(length > 0.0, length, 1.0)
            if smooth:
                vn = np.asarray(mesh.vertex_normals if vertex_normals is None else vertex_normals, dtype=np.float64)
                if vn.shape == vertices.shape:
                    cn = vn[faces]
                elif vn.shape == faces.shape + (3,):  # per-corner (split / custom) normals
                    cn = vn
                else:
                    raise ValueError("vertex_normals must be (V, 3) per vertex or (F, 3, 3) per corner")
            else:
                cn = np.repeat(ng[:, None, :], 3, axis=1)
            n = int(keep.sum())
            v0s.append(tri[keep, 0]); e1s.append(e1[keep]); e2s.append(e2[keep]); ngs.append(ng[keep])
            corner_normals.append(cn[keep])
            kinds.append(np.full(n, kind, dtype=np.int8)); mesh_index.append(np.full(n, index, dtype=np.int64))
            face_index.append(np.nonzero(keep)[0]); iors.append(np.full(n, ior)); smooths.append(np.full(n, smooth))

        for i, entry in enumerate(glass_meshes):
            mesh, ior, smooth, vertex_normals = _normalise_glass_entry(entry)
            if not ior > 0.0:
                raise ValueError(f"glass mesh {i}: IOR must be positive, got {ior}")
            add(mesh, 1, i, ior, smooth, vertex_normals)
        for i, mesh in enumerate(opaque_meshes):
            add(mesh, 0, i, 0.0, False, None)

        def cat(parts, shape, dtype):
            return np.concatenate(parts) if parts else np.zeros(shape, dtype=dtype)

        self.v0 = cat(v0s, (0, 3), np.float64)
        self.e1 = cat(e1s, (0, 3), np.float64)
        self.e2 = cat(e2s, (0, 3), np.float64)
        self.ng = cat(ngs, (0, 3), np.float64)
        self.corner_normals = cat(corner_normals, (0, 3, 3), np.float64)
        self.is_glass = cat(kinds, (0,), np.int8).astype(bool)
        self.mesh_index = cat(mesh_index, (0,), np.int64)
        self.face_index = cat(face_index, (0,), np.int64)
        self.ior = cat(iors, (0,), np.float64)
        self.smooth = cat(smooths, (0,), bool)
        self.count = len(self.v0)
        # structure-of-arrays copies for the intersection kernels
        self._v0c = tuple(np.ascontiguousarray(self.v0[:, k]) for k in range(3))
        self._e1c = tuple(np.ascontiguousarray(self.e1[:, k]) for k in range(3))
        self._e2c = tuple(np.ascontiguousarray(self.e2[:, k]) for k in range(3))

        if self.count:
            corners = np.stack([self.v0, self.v0 + self.e1, self.v0 + self.e2], axis=1)
            lo, hi = corners.reshape(-1, 3).min(axis=0), corners.reshape(-1, 3).max(axis=0)
            self.scale = float(max(np.linalg.norm(hi - lo), 1e-300))
        else:
            corners = np.zeros((0, 3, 3))
            self.scale = 1.0

        # Blocks: Morton-ordered runs of block_size triangles, padded with -1.
        order = _morton_order(corners.mean(axis=1)) if self.count else np.zeros(0, dtype=np.int64)
        blocks = -(-self.count // block_size)
        padded = np.full(blocks * block_size, -1, dtype=np.int64)
        padded[: self.count] = order
        self.block_tris = padded.reshape(blocks, block_size)
        safe = np.where(self.block_tris >= 0, self.block_tris, self.block_tris[:, :1])
        block_corners = corners[safe].reshape(blocks, -1, 3)
        pad = 1e-9 * self.scale
        self.block_lo = block_corners.min(axis=1) - pad
        self.block_hi = block_corners.max(axis=1) + pad
        # Groups: consecutive runs of group_size blocks (still Morton order), padded with -1.
        groups = -(-blocks // group_size)
        padded = np.full(groups * group_size, -1, dtype=np.int64)
        padded[:blocks] = np.arange(blocks)
        self.group_blocks = padded.reshape(groups, group_size)
        safe = np.where(self.group_blocks >= 0, self.group_blocks, self.group_blocks[:, :1])
        self.group_lo = self.block_lo[safe].min(axis=1) if blocks else np.zeros((0, 3))
        self.group_hi = self.block_hi[safe].max(axis=1) if blocks else np.zeros((0, 3))

    # ------------------------------------------------------------------ intersection

    def intersect(self, origins, directions, skip_prim=None, t_eps=None, accelerate=True):
        """Nearest hit per ray with t > t_eps, skipping triangle ``skip_prim`` (-1: none).

        Returns (t (N,), prim (N,) int, -1 for a miss, u (N,), v (N,)) with the
        Moller-Trumbore barycentrics (weight of vertex 1 and vertex 2).
        """
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        n = len(origins)
        if skip_prim is None:
            skip_prim = np.full(n, -1, dtype=np.int64)
        if t_eps is None:
            t_eps = 1e-9 * self.scale
        best_t = np.full(n, np.inf)
        best_prim = np.full(n, -1, dtype=np.int64)
        best_u = np.zeros(n)
        best_v = np.zeros(n)
        if n == 0 or self.count == 0:
            return best_t, best_prim, best_u, best_v
        if accelerate:
            self._intersect_blocks(origins, directions, skip_prim, t_eps, best_t, best_prim, best_u, best_v)
        else:
            self._intersect_brute(origins, directions, skip_prim, t_eps, best_t, best_prim, best_u, best_v)
        return best_t, best_prim, best_u, best_v

    @staticmethod
    def _moller_trumbore(o, d, v0, e1, e2):
        """Moller-Trumbore on component tuples: each of o, d, v0, e1, e2 is (x, y, z) of
        mutually broadcastable arrays. Returns (t with inf for a miss, u, v)."""
        ox, oy, oz = o
        dx, dy, dz = d
        ax, ay, az = v0
        e1x, e1y, e1z = e1
        e2x, e2y, e2z = e2
        px = dy * e2z - dz * e2y
        py = dz * e2x - dx * e2z
        pz = dx * e2y - dy * e2x
        det = e1x * px + e1y * py + e1z * pz
        ok = np.abs(det) > 1e-300
        inv = 1.0 / np.where(ok, det, 1.0)
        sx, sy, sz = ox - ax, oy - ay, oz - az
        u = (sx * px + sy * py + sz * pz) * inv
        qx = sy * e1z - sz * e1y
        qy = sz * e1x - sx * e1z
        qz = sx * e1y - sy * e1x
        v = (dx * qx + dy * qy + dz * qz) * inv
        t = (e2x * qx + e2y * qy + e2z * qz) * inv
        ok &= (u >= -_BARY_TOL) & (v >= -_BARY_TOL) & (u + v <= 1.0 + _BARY_TOL)
        return np.where(ok, t, np.inf), u, v

    def _intersect_brute(self, o, d, skip, t_eps, best_t, best_prim, best_u, best_v, budget=2_000_000):
        ray_chunk = max(1, min(len(o), budget // max(self.count, 1)))
        tri_chunk = max(1, budget // ray_chunk)
        for r0 in range(0, len(o), ray_chunk):
            rs = slice(r0, r0 + ray_chunk)
            oo = tuple(o[rs, k, None] for k in range(3))
            dd = tuple(d[rs, k, None] for k in range(3))
            for c0 in range(0, self.count, tri_chunk):
                cs = slice(c0, c0 + tri_chunk)
                t, u, v = self._moller_trumbore(oo, dd, tuple(c[None, cs] for c in self._v0c),
                                                tuple(c[None, cs] for c in self._e1c),
                                                tuple(c[None, cs] for c in self._e2c))
                ids = np.arange(c0, min(c0 + tri_chunk, self.count))
                t = np.where((t > t_eps) & (ids[None, :] != skip[rs, None]), t, np.inf)
                j = np.argmin(t, axis=1)
                rows = np.arange(t.shape[0])
                tj = t[rows, j]
                better = tj < best_t[rs]
                idx = np.arange(r0, r0 + t.shape[0])[better]
                best_t[idx] = tj[better]
                best_prim[idx] = ids[j[better]]
                best_u[idx] = u[rows, j][better]
                best_v[idx] = v[rows, j][better]

    @staticmethod
    def _slab_hits(o, inv_d, lo, hi):
        """Ray/AABB overlap along the ray (t >= 0), broadcasting (..., 3) arrays -> (hit, entry t)."""
        with np.errstate(invalid="ignore", over="ignore"):
            t1 = (lo - o) * inv_d
            t2 = (hi - o) * inv_d
        near = np.minimum(t1, t2).max(axis=-1)
        far = np.maximum(t1, t2).min(axis=-1)
        return (far >= near) & (far >= 0.0), near

    def _intersect_blocks(self, o, d, skip, t_eps, best_t, best_prim, best_u, best_v, budget=1_000_000,
                          pair_budget=200_000):
        groups, group_size = self.group_blocks.shape
        block_size = self.block_tris.shape[1]
        safe_d = np.where(np.abs(d) < 1e-300, np.where(d < 0, -1e-300, 1e-300), d)
        inv_d = 1.0 / safe_d
        ray_chunk = max(1, budget // (3 * groups))
        group_chunk = max(1, budget // (3 * group_size))
        pair_chunk = max(1, pair_budget // block_size)
        for r0 in range(0, len(o), ray_chunk):
            rs = slice(r0, r0 + ray_chunk)
            hit, _ = self._slab_hits(o[rs, None], inv_d[rs, None], self.group_lo[None], self.group_hi[None])
            ray_g, group = np.nonzero(hit)
            ray_g += r0
            pair_ray, pair_block, pair_near = [], [], []
            for g0 in range(0, len(ray_g), group_chunk):
                rg = ray_g[g0:g0 + group_chunk]
                blocks = self.group_blocks[group[g0:g0 + group_chunk]]  # (P, G)
                safe_blocks = np.where(blocks >= 0, blocks, 0)
                crossed, near = self._slab_hits(o[rg, None], inv_d[rg, None], self.block_lo[safe_blocks],
                                                self.block_hi[safe_blocks])
                rows, cols = np.nonzero(crossed & (blocks >= 0))
                pair_ray.append(rg[rows]); pair_block.append(blocks[rows, cols]); pair_near.append(near[rows, cols])
            if not pair_ray:
                continue
            pair_ray, pair_block, pair_near = (np.concatenate(x) for x in (pair_ray, pair_block, pair_near))
            if not len(pair_ray):
                continue
            # Visit each ray's blocks nearest box first, in rounds of doubling size, and drop
            # blocks whose box starts beyond the best hit so far (boxes are padded, so a hit
            # inside a box has t >= its entry t: the cull is exact).
            order = np.lexsort((pair_near, pair_ray))
            pair_ray, pair_block, pair_near = pair_ray[order], pair_block[order], pair_near[order]
            first = np.r_[0, np.flatnonzero(np.diff(pair_ray)) + 1]
            rank = np.arange(len(pair_ray)) - np.repeat(first, np.diff(np.r_[first, len(pair_ray)]))
            low, high, top = 0, 2, int(rank.max()) + 1
            while low < top:
                sel = (rank >= low) & (rank < high)
                sel &= pair_near <= best_t[pair_ray]
                self._intersect_pairs(o, d, skip, t_eps, pair_ray[sel], pair_block[sel], pair_chunk,
                                      best_t, best_prim, best_u, best_v)
                low, high = high, 2 * high

    def _intersect_pairs(self, o, d, skip, t_eps, ray_of_pair, block_of_pair, pair_chunk,
                         best_t, best_prim, best_u, best_v):
        for p0 in range(0, len(ray_of_pair), pair_chunk):
            rp = ray_of_pair[p0:p0 + pair_chunk]
            tris = self.block_tris[block_of_pair[p0:p0 + pair_chunk]]  # (P, B)
            valid_tri = tris >= 0
            safe_tris = np.where(valid_tri, tris, 0)
            t, u, v = self._moller_trumbore(tuple(o[rp, k, None] for k in range(3)),
                                            tuple(d[rp, k, None] for k in range(3)),
                                            tuple(c[safe_tris] for c in self._v0c),
                                            tuple(c[safe_tris] for c in self._e1c),
                                            tuple(c[safe_tris] for c in self._e2c))
            t = np.where(valid_tri & (t > t_eps) & (tris != skip[rp, None]), t, np.inf)
            j = np.argmin(t, axis=1)
            rows = np.arange(len(rp))
            tj = t[rows, j]
            hit = np.isfinite(tj)
            rp, j, tj, rows = rp[hit], j[hit], tj[hit], rows[hit]
            if not len(rp):
                continue
            # per-ray minimum over its pairs and what earlier chunks found
            np.minimum.at(best_t, rp, tj)
            winner = tj == best_t[rp]
            rp, rows, j = rp[winner], rows[winner], j[winner]
            best_prim[rp] = tris[rows, j]
            best_u[rp] = u[rows, j]
            best_v[rp] = v[rows, j]

    def shading_normal(self, prim, u, v):
        """Unit shading normal (not oriented) at barycentrics (u, v) of triangles ``prim``."""
        cn = self.corner_normals[prim]
        n = (1.0 - u - v)[:, None] * cn[:, 0] + u[:, None] * cn[:, 1] + v[:, None] * cn[:, 2]
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.where(length > 0.0, n / np.where(length > 0.0, length, 1.0), self.ng[prim])


# --------------------------------------------------------------------------- tracing


def trace_rays(scene, origins, directions, max_interfaces=16, accelerate=True, tir_reflections=0):
    """Trace N rays (origins (N,3), directions (N,3)) through ``scene``; see trace_refraction."""
    origins = np.array(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.array(directions, dtype=np.float64).reshape(-1, 3)
    n = len(directions)
    if len(origins) == 1 and n != 1:
        origins = np.repeat(origins, n, axis=0)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)

    position = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    interfaces = np.zeros(n, dtype=np.int64)
    reflections = np.zeros(n, dtype=np.int64)
    opaque_index = np.full(n, -1, dtype=np.int64)
    opaque_face = np.full(n, -1, dtype=np.int64)
    reason = np.full(n, REASON_ESCAPED, dtype=np.int8)
    final_dir = directions.copy()

    active = np.arange(n)
    o, d = origins.copy(), directions.copy()
    skip = np.full(n, -1, dtype=np.int64)
    while len(active):
        t, prim, u, v = scene.intersect(o, d, skip, accelerate=accelerate)
        hit = prim >= 0
        # escaped: reason already ESCAPED, nothing to write
        active, o, d, t, prim, u, v = active[hit], o[hit], d[hit], t[hit], prim[hit], u[hit], v[hit]
        p = o + t[:, None] * d
        glass = scene.is_glass[prim]

        opaque = ~glass
        ids = active[opaque]
        valid[ids] = True
        reason[ids] = REASON_VALID
        position[ids] = p[opaque]
        opaque_index[ids] = scene.mesh_index[prim[opaque]]
        opaque_face[ids] = scene.face_index[prim[opaque]]
        final_dir[ids] = d[opaque]

        active, p, d, prim, u, v = active[glass], p[glass], d[glass], prim[glass], u[glass], v[glass]
        over = interfaces[active] >= max_interfaces
        reason[active[over]] = REASON_BOUNCE_LIMIT
        final_dir[active[over]] = d[over]
        keep = ~over
        active, p, d, prim, u, v = active[keep], p[keep], d[keep], prim[keep], u[keep], v[keep]
        if not len(active):
            break

        ng = scene.ng[prim]
        backfacing = np.sum(ng * d, axis=1) > 0.0  # Cycles: dot(Ng, -D) < 0
        sign = np.where(backfacing, -1.0, 1.0)[:, None]
        normal = sign * scene.shading_normal(prim, u, v)  # flipped with Ng, as Cycles does
        ior = scene.ior[prim]
        eta = np.where(backfacing, ior, 1.0 / ior)
        cos_i = -np.sum(normal * d, axis=1)
        new_d, tir = _refract(d, normal, eta)
        wrong_side = cos_i <= 0.0
        tir &= ~wrong_side
        reflections[active[tir]] += 1
        reflected = tir & (reflections[active] <= tir_reflections)
        new_d[reflected] = d[reflected] + 2.0 * cos_i[reflected, None] * normal[reflected]
        lost = tir & ~reflected
        interfaces[active[~tir]] += 1
        interfaces[active[lost]] += 1
        reason[active[wrong_side]] = REASON_SHADING_NORMAL
        reason[active[lost]] = REASON_TIR
        final_dir[active[wrong_side | lost]] = d[wrong_side | lost]
        go = ~(wrong_side | lost)
        active, o, d, skip = active[go], p[go], new_d[go], prim[go]
        final_dir[active] = d

    return dict(position=position, valid=valid, interfaces=interfaces, reflections=reflections,
                hit_opaque_index=opaque_index,
                opaque_face=opaque_face, reason=reason, direction=final_dir)


def trace_refraction(origin, directions, glass_meshes, opaque_meshes, max_interfaces=16, accelerate=True,
                     scene=None, tir_reflections=0):
    """Refracted first-opaque-hit for every camera ray.

    ``origin``: (3,) camera position; ``directions``: (H, W, 3) ray directions (normalised
    here), e.g. from ``ssnrb.ml.camera.camera_ray_directions``.
    ``glass_meshes``: list of ``(trimesh.Trimesh, ior)`` / ``(mesh, ior, smooth)`` /
    ``(mesh, ior, smooth, normals)`` in world space (smooth defaults to False; see Scene).
    ``opaque_meshes``: list of trimesh.Trimesh in world space.
    ``max_interfaces``: the most glass refractions a valid path may have.
    ``tir_reflections``: the most total internal reflections it may have (0: the first ends it).
    ``scene``: a prebuilt :class:`Scene` (then the mesh lists are ignored).

    Returns a dict of (H, W[, 3]) arrays:
      ``position``: world position of the opaque hit (NaN where invalid);
      ``valid``: bool, the path reached an opaque surface;
      ``interfaces``: glass interfaces crossed (refracted at, or failed at; reflections not counted);
      ``reflections``: total internal reflections met (the last one ends the path where over the limit);
      ``hit_opaque_index``: 0-based index into ``opaque_meshes``, -1 where invalid;
      ``opaque_face``: face index within that opaque mesh, -1 where invalid;
      ``reason``: REASON_* code of the termination;
      ``direction``: the ray direction at the termination (the arriving one for opaque).
    """
    directions = np.asarray(directions, dtype=np.float64)
    shape = directions.shape[:-1]
    if scene is None:
        scene = Scene(glass_meshes, opaque_meshes)
    flat = trace_rays(scene, np.asarray(origin, dtype=np.float64).reshape(1, 3), directions.reshape(-1, 3),
                      max_interfaces=max_interfaces, accelerate=accelerate, tir_reflections=tir_reflections)
    return {key: value.reshape(shape + value.shape[1:]) for key, value in flat.items()}
