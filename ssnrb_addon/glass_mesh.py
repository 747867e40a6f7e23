"""The glass objects' own triangles, read from the scene for the prior's mesh path (image_space/mesh_trace.py).

World space, as evaluated (modifiers applied) at the current frame: per glass slot its triangles'
corners and their shading normals (Blender's corner normals: a flat face gives its face normal, a
smooth one the vertex normals that Cycles interpolates), as one (L, T, 6, 3) float32 array
zero-padded to the longest. Objects over MESH_TRIANGLE_LIMIT triangles get no rows, nor do the
largest ones where the padded array would pass MESH_ARRAY_BYTES: the prior stays screen-space for
them. The export stores each object's rows once per distinct content (contract.GLASS_MESHES_DIR,
named in frame.json) and the preview passes the array with B's inputs, so both run the same prior.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..image_space.mesh_trace import MESH_ARRAY_BYTES, MESH_TRIANGLE_LIMIT

_TRIANGLE_BYTES = 6 * 3 * 4  # a (6, 3) float32 row


def world_triangles(obj, depsgraph, limit: int | None = None) -> np.ndarray | None:
    """(T, 6, 3) float64 world corners and shading normals of one object as evaluated, None when it is not a
    mesh or has more than ``limit`` triangles (glass is always a mesh: roles.gather_roles)."""
    if obj.type != "MESH" or (limit is not None and len(obj.data.polygons) > limit):
        return None
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        count = len(mesh.loop_triangles)
        if count == 0 or (limit is not None and count > limit):
            return None
        vertices = np.empty(len(mesh.vertices) * 3, np.float64)
        mesh.vertices.foreach_get("co", vertices)
        corners = np.empty(count * 3, np.int64)
        mesh.loop_triangles.foreach_get("vertices", corners)
        loops = np.empty(count * 3, np.int64)
        mesh.loop_triangles.foreach_get("loops", loops)
        corner_normals = np.empty(len(mesh.corner_normals) * 3, np.float64)
        mesh.corner_normals.foreach_get("vector", corner_normals)
        matrix = np.array(evaluated.matrix_world, np.float64)
    finally:
        evaluated.to_mesh_clear()
    world = vertices.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]
    normals = corner_normals.reshape(-1, 3)[loops] @ np.linalg.inv(matrix[:3, :3])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return np.concatenate([world[corners].reshape(-1, 3, 3), normals.reshape(-1, 3, 3)], axis=1)


def glass_mesh_array(scene, roles, triangles: list | None = None, left_out: set | None = None) -> np.ndarray | None:
    """(L, T, 6, 3) float32 for the glass slots of ``roles`` (roles.SceneRoles), or None when no glass object is
    small enough to trace against its triangles; ``triangles``: world_triangles of each slot at this frame, when read
    already. ``left_out`` gains the slots whose object the prior will trace in screen space (over
    MESH_TRIANGLE_LIMIT triangles, or among the largest past MESH_ARRAY_BYTES), so the export can name them."""
    if triangles is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
        per_slot = [world_triangles(scene.objects[glass.name], depsgraph, MESH_TRIANGLE_LIMIT) for glass in roles.glass]
        over = {slot for slot, t in enumerate(per_slot) if t is None}
    else:
        over = {slot for slot, t in enumerate(triangles) if t is not None and len(t) > MESH_TRIANGLE_LIMIT}
        per_slot = [None if slot in over else t for slot, t in enumerate(triangles)]
    longest = max((len(t) for t in per_slot if t is not None), default=0)
    while longest and len(per_slot) * longest * _TRIANGLE_BYTES > MESH_ARRAY_BYTES:  # the largest stay screen-space
        over |= {slot for slot, t in enumerate(per_slot) if t is not None and len(t) == longest}
        per_slot = [None if slot in over else t for slot, t in enumerate(per_slot)]
        longest = max((len(t) for t in per_slot if t is not None), default=0)
    if left_out is not None:
        left_out |= over
    if not longest:
        return None
    array = np.zeros((len(per_slot), longest, 6, 3), np.float32)
    for slot, triangles in enumerate(per_slot):
        if triangles is not None:
            array[slot, :len(triangles)] = triangles.astype(np.float32)
    return array
