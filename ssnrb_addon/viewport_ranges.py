"""Draw what will vary in the viewport: location boxes of movable objects and the camera orbit.

The geometry is plain numpy (tested); the GPU drawing is registered only with a UI.
"""

from __future__ import annotations


import bpy
import numpy as np

from .sampling import orbit_location

BOX_EDGES = ((0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def box_segments(low, high) -> np.ndarray:
    corners = np.array([[(low, high)[i >> 0 & 1][0], (low, high)[i >> 1 & 1][1], (low, high)[i >> 2 & 1][2]]
                        for i in range(8)], dtype=np.float64)
    return np.array([[corners[a], corners[b]] for a, b in BOX_EDGES])


def orbit_segments(camera: dict, steps: int = 24) -> np.ndarray:
    """The orbit's shell patch: arcs at min/max radius and elevation, lines at the azimuth limits."""
    target = camera["target"]
    (r0, r1), (a0, a1), (e0, e1) = camera["radius"], camera["azimuth"], camera["elevation"]
    segments = []
    for radius in (r0, r1):
        for elevation in (e0, e1):
            arc = [orbit_location(target, radius, a, elevation) for a in np.linspace(a0, a1, steps)]
            segments += list(zip(arc[:-1], arc[1:]))
        for azimuth in (a0, a1):
            arc = [orbit_location(target, radius, azimuth, e) for e in np.linspace(e0, e1, max(steps // 3, 2))]
            segments += list(zip(arc[:-1], arc[1:]))
    for azimuth in (a0, a1):
        for elevation in (e0, e1):
            segments.append((orbit_location(target, r0, azimuth, elevation), orbit_location(target, r1, azimuth,
                                                                                            elevation)))
    return np.array(segments, dtype=np.float64)


def range_segments(scene) -> np.ndarray:
    """All segments to draw for the scene's current SSNRB settings (no validation errors here)."""
    parts = []
    for obj in scene.objects:
        s = obj.ssnrb
        if s.movable or (obj.type == "LIGHT" and s.variable_light and s.movable):
            base = np.array(obj.location)
            parts.append(box_segments(base + np.minimum(s.location_min, s.location_max),
                                      base + np.maximum(s.location_min, s.location_max)))
    settings = scene.ssnrb
    if settings.camera_mode == "ORBIT":
        parts.append(orbit_segments({
            "target": list(settings.camera_target), "radius": [settings.radius_min, settings.radius_max],
            "azimuth": [settings.azimuth_min, settings.azimuth_max],
            "elevation": [settings.elevation_min, settings.elevation_max]}))
    return np.concatenate(parts) if parts else np.zeros((0, 2, 3))


_handle = None


def _draw():
    import gpu
    from gpu_extras.batch import batch_for_shader

    scene = bpy.context.scene
    if scene is None or not getattr(scene, "ssnrb", None) or not scene.ssnrb.show_ranges:
        return
    segments = range_segments(scene)
    if not len(segments):
        return
    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    batch = batch_for_shader(shader, "LINES", {"pos": segments.reshape(-1, 3).astype(np.float32).tolist()})
    gpu.state.blend_set("ALPHA")
    shader.uniform_float("color", (1.0, 0.55, 0.1, 0.8))
    batch.draw(shader)
    gpu.state.blend_set("NONE")


def register():
    global _handle
    if not bpy.app.background and _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(_draw, (), "WINDOW", "POST_VIEW")


def unregister():
    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
