"""Apply a sampled scene state (plain dict from sampling.py) to Blender objects."""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix, Vector

from .scratch import Scratch


def remember_transforms(scratch: Scratch, scene, roles) -> None:
    names = set(roles.variation["movables"]) | set(roles.variation["lights"]) | {roles.camera.name}
    for name in names:
        obj = scene.objects[name]
        scratch.set(obj, "location", obj.location.copy())
        scratch.set(obj, "rotation_euler", obj.rotation_euler.copy())
        if obj.type == "LIGHT":
            scratch.set(obj.data, "energy", obj.data.energy)
            scratch.set(obj.data, "color", obj.data.color.copy())
    scratch.set(roles.camera, "matrix_world", roles.camera.matrix_world.copy())
    scratch.set(scene, "frame_current", scene.frame_current)


def apply_state(scene, roles, state: dict) -> None:
    camera_state = state["camera"]
    if "timeline_frame" in camera_state:
        scene.frame_set(int(camera_state["timeline_frame"]))
    for name, values in state["objects"].items():
        obj = scene.objects[name]
        obj.location = values["location"]
        obj.rotation_euler = values["rotation_euler"]
    for name, values in state["lights"].items():
        obj = scene.objects[name]
        obj.data.energy = values["energy"]
        obj.data.color = values["color"]
        obj.location = values["location"]
    if "location" in camera_state:
        camera = roles.camera
        location = Vector(camera_state["location"])
        rotation = (Vector(camera_state["look_at"]) - location).to_track_quat("-Z", "Y")
        camera.matrix_world = Matrix.LocRotScale(location, rotation, camera.matrix_world.to_scale())
    bpy.context.view_layer.update()


def camera_record(scene, camera, resolution: int, height: int = 0) -> dict:
    """V (world->view, no scale) and P (view->clip, OpenGL) as the contract defines them, for a frame
    ``resolution`` pixels wide and ``height`` high (0: square, as datasets are; the preview keeps the
    render's aspect, with the camera's sensor fit)."""
    height = height or resolution
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = camera.evaluated_get(depsgraph)
    world = evaluated.matrix_world.normalized()
    view = world.inverted()
    projection = evaluated.calc_matrix_camera(depsgraph, x=resolution, y=height)
    data = evaluated.data
    return {
        "view": np.array(view, dtype=np.float64).tolist(),
        "projection": np.array(projection, dtype=np.float64).tolist(),
        "location": list(world.translation),
        "near": data.clip_start,
        "far": data.clip_end,
        "type": data.type,
        "fov": data.angle if data.type == "PERSP" else None,
        "ortho_scale": data.ortho_scale if data.type == "ORTHO" else None,
        "aspect": resolution / height,
    }
