"""Mesh data as numpy arrays -> Blender meshes, UV atlases (xatlas), imported files (trimesh)."""

from __future__ import annotations

import itertools
from pathlib import Path

import bpy
import numpy as np

from ...errors import SsnrbError


def create_mesh_object(name: str, vertices: np.ndarray, triangles: np.ndarray, uv_maps: dict | None = None,
                       smooth: bool = True, collection=None):
    """uv_maps: name -> per-corner UVs (T, 3, 2); the first map is the one rendered."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(vertices, dtype=np.float64).tolist(), [],
                     np.asarray(triangles, dtype=np.int64).tolist())
    mesh.update()
    for map_name, corner_uvs in (uv_maps or {}).items():
        layer = mesh.uv_layers.new(name=map_name)
        layer.data.foreach_set("uv", np.asarray(corner_uvs, dtype=np.float32).reshape(-1))
    if uv_maps:
        mesh.uv_layers[next(iter(uv_maps))].active_render = True
    mesh.polygons.foreach_set("use_smooth", [smooth] * len(mesh.polygons))
    obj = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def xatlas_corner_uvs(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, int]:
    """A chart atlas (discontinuous, the case UV prediction struggles with): corner UVs and chart count."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.asarray(vertices, dtype=np.float32), np.asarray(triangles, dtype=np.uint32))
    atlas.generate()
    mapping, new_triangles, uvs = atlas.get_mesh(0)
    if not np.array_equal(mapping[new_triangles], triangles):
        raise SsnrbError("xatlas reordered the triangles; cannot transfer its UVs")
    return uvs[new_triangles], int(atlas.chart_count)


def spherical_corner_uvs(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """A smooth projection around the centroid (continuous except along one seam)."""
    centred = vertices - vertices.mean(axis=0)
    corners = centred[triangles]                                   # (T, 3, 3)
    u = (np.arctan2(corners[..., 1], corners[..., 0]) / (2 * np.pi)) % 1.0
    radius = np.linalg.norm(corners, axis=-1) + 1e-12
    v = np.arccos(np.clip(corners[..., 2] / radius, -1, 1)) / np.pi
    # Keep each triangle on one side of the seam so it does not span the whole texture.
    wrap = (u.max(axis=1, keepdims=True) - u.min(axis=1, keepdims=True)) > 0.5
    u = np.where(wrap & (u < 0.5), u + 1.0, u)
    return np.stack([u, 1.0 - v], axis=-1)


def load_mesh_file(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices, triangles and (if the file has them) per-corner UVs, via trimesh."""
    import trimesh

    file = Path(path)
    if not file.is_file():
        raise SsnrbError(f"model file {file} not found")
    if file.suffix.lower() not in (".obj", ".ply", ".glb", ".gltf", ".stl", ".off"):
        raise SsnrbError(f"model file {file}: unsupported format {file.suffix!r}; use .obj, .ply or .glb")
    try:
        loaded = trimesh.load(str(file), force="mesh", process=False)
    except Exception as error:
        raise SsnrbError(f"model file {file} could not be read ({error})")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise SsnrbError(f"model file {file} holds no triangles: export it as a mesh with faces")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.all(np.isfinite(vertices)):
        raise SsnrbError(f"model file {file} has non-finite vertex positions")
    triangles = np.asarray(loaded.faces, dtype=np.int64)
    uv = getattr(loaded.visual, "uv", None)
    corner_uvs = np.asarray(uv)[triangles] if uv is not None and len(uv) == len(vertices) else None
    return vertices, triangles, corner_uvs


def fit_into_box(vertices: np.ndarray, centre, size: float) -> np.ndarray:
    """Scale uniformly so the largest extent is `size`, centre on `centre`, rest on its bottom."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    scale = size / max(float((hi - lo).max()), 1e-9)
    fitted = (vertices - (lo + hi) / 2) * scale
    fitted[:, 2] -= fitted[:, 2].min()
    return fitted + np.array([centre[0], centre[1], centre[2]])


def uv_sphere(radius: float, rings: int = 24, segments: int = 48, scale=(1.0, 1.0, 1.0)):
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring_points = np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                            np.outer(np.cos(theta), np.ones_like(phi))], axis=-1).reshape(-1, 3)
    vertices = np.vstack([[0, 0, 1], ring_points, [0, 0, -1]]) * radius * np.asarray(scale)
    top, bottom = 0, len(vertices) - 1
    triangles = []
    ring = lambda r, s: 1 + r * segments + s % segments  # noqa: E731
    for s in range(segments):
        triangles.append([top, ring(0, s), ring(0, s + 1)])
        triangles.append([bottom, ring(rings - 2, s + 1), ring(rings - 2, s)])
    for r in range(rings - 2):
        for s in range(segments):
            a, b, c, d = ring(r, s), ring(r, s + 1), ring(r + 1, s + 1), ring(r + 1, s)
            triangles += [[a, d, c], [a, c, b]]
    return vertices, np.array(triangles)


def hemisphere_shell(outer: float, thickness: float, rings: int = 16, segments: int = 48):
    """A closed glass dome: outer and inner hemispheres joined by a flat ring at z = 0."""
    inner = outer - thickness
    theta = np.linspace(0, np.pi / 2, rings + 1)[1:]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    shell = np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                      np.outer(np.cos(theta), np.ones_like(phi))], axis=-1).reshape(-1, 3)
    count = len(shell)
    vertices = np.vstack([[0, 0, outer], shell * outer, [0, 0, inner], shell * inner])
    ring = lambda base, r, s: base + 1 + r * segments + s % segments  # noqa: E731
    outer_base, inner_base = 0, count + 1
    triangles = []
    for s in range(segments):
        triangles.append([outer_base, ring(outer_base, 0, s), ring(outer_base, 0, s + 1)])
        triangles.append([inner_base, ring(inner_base, 0, s + 1), ring(inner_base, 0, s)])
    for r in range(rings - 1):
        for s in range(segments):
            a, b = ring(outer_base, r, s), ring(outer_base, r, s + 1)
            c, d = ring(outer_base, r + 1, s + 1), ring(outer_base, r + 1, s)
            triangles += [[a, d, c], [a, c, b]]
            a, b = ring(inner_base, r, s), ring(inner_base, r, s + 1)
            c, d = ring(inner_base, r + 1, s + 1), ring(inner_base, r + 1, s)
            triangles += [[a, c, d], [a, b, c]]
    last = rings - 1
    for s in range(segments):  # the rim joins the outer and inner equators
        a, b = ring(outer_base, last, s), ring(outer_base, last, s + 1)
        c, d = ring(inner_base, last, s + 1), ring(inner_base, last, s)
        triangles += [[a, d, c], [a, c, b]]
    return vertices, np.array(triangles)


# Vertices closer than this share of the object's bounding-box diagonal are one point: importers (glTF,
# FBX) split vertices at hard edges and UV seams, which leaves the surface closed but its topology open.
WELD_TOLERANCE = 1e-5


def welded_vertices(positions: np.ndarray, tolerance: float) -> np.ndarray:
    """(V,3) positions -> (V,) id shared by each group of coincident vertices. Vertices in one cell of a grid
    of size 2*tolerance share an id; eight grids, offset by half a cell per axis in every combination, make
    sure two vertices closer than ``tolerance`` on each axis share a cell in one of them. Ids spread through
    the grids until every connected group holds its smallest index."""
    labels = np.arange(len(positions))
    grids = []
    for shift in itertools.product((0.0, 0.5), repeat=3):
        cells = np.floor(positions / (2 * tolerance) + np.array(shift)).astype(np.int64)
        _, inverse = np.unique(cells, axis=0, return_inverse=True)
        grids.append(inverse.reshape(-1))
    while True:
        before = labels
        for inverse in grids:
            smallest = np.full(int(inverse.max(initial=-1)) + 1, len(positions), dtype=labels.dtype)
            np.minimum.at(smallest, inverse, labels)
            labels = smallest[inverse]
        if np.array_equal(labels, before):
            return labels


def edge_uses(obj, tolerance: float | None = None) -> np.ndarray:
    """How many faces use each edge of the mesh, with coincident vertices (``tolerance`` in object space, by
    default WELD_TOLERANCE of the bounding-box diagonal) merged first."""
    mesh = obj.data
    positions = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", positions)
    positions = positions.reshape(-1, 3)
    if tolerance is None:
        diagonal = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0))) if len(positions) else 0.0
        tolerance = max(diagonal * WELD_TOLERANCE, 1e-12)
    welded = welded_vertices(positions, tolerance)
    loop_vertex = np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("vertex_index", loop_vertex)
    starts = np.empty(len(mesh.polygons), dtype=np.int64)
    totals = np.empty(len(mesh.polygons), dtype=np.int64)
    mesh.polygons.foreach_get("loop_start", starts)
    mesh.polygons.foreach_get("loop_total", totals)
    following = np.arange(len(loop_vertex)) + 1
    last = starts + totals - 1
    following[last] = starts  # each polygon's last corner closes to its first
    a, b = welded[loop_vertex], welded[loop_vertex[following]]
    keep = a != b  # an edge collapsed by the merge is no edge
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)[keep]
    _, counts = np.unique(pairs, axis=0, return_counts=True)
    return counts


def closed_surface_problem(obj) -> str | None:
    """Why a mesh cannot bound a volume of glass (open or non-manifold edges once coincident vertices are
    merged), or None: the test is on the surface's geometry, not on how its vertices happen to be split."""
    uses = edge_uses(obj)
    open_edges, shared = int((uses == 1).sum()), int((uses > 2).sum())
    if open_edges:
        return f"{open_edges} open edge(s) (holes)"
    if shared:
        return f"{shared} edge(s) shared by more than two faces (non-manifold)"
    return None
