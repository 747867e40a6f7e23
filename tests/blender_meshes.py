"""Blender objects as world-space trimesh meshes for tests/reference_tracer.py.

Only reads attributes of the object it is given (no bpy import), so tests in this process
and scripts that drive an installed copy of the extension share it.
"""

from __future__ import annotations

import numpy as np
import trimesh


def world_mesh(obj):
    """(world-space trimesh of obj's triangles, smooth shading?, per-corner normals (F, 3, 3)) as Blender has them."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    vertices = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", vertices)
    matrix = np.array(obj.matrix_world)
    vertices = vertices.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]
    triangles = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
    mesh.loop_triangles.foreach_get("vertices", triangles)
    loops = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
    mesh.loop_triangles.foreach_get("loops", loops)
    corner = np.array([tuple(n.vector) for n in mesh.corner_normals])[loops]
    normal_matrix = np.linalg.inv(matrix[:3, :3]).T
    corner = corner @ normal_matrix.T
    corner /= np.linalg.norm(corner, axis=1, keepdims=True)
    smooth = any(p.use_smooth for p in mesh.polygons)
    return trimesh.Trimesh(vertices, triangles.reshape(-1, 3), process=False), smooth, corner.reshape(-1, 3, 3)
