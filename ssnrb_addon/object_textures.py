"""Per-object albedo textures in UV space, baked once per dataset (the UV baseline's lookup).

The bake reads the same instrumented albedo (TARGET_ALBEDO mode: surfaces emit their
albedo) as the screen texture and the ray-traced reference, so all three agree.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ..formats import contract
from ..formats.exr import write_exr
from . import render_modes
from .scratch import Scratch


def texture_relpath(index: int) -> str:
    return f"{contract.OBJECT_TEXTURES_DIR}/object_{index:03d}.exr"


def has_uv(obj) -> bool:
    return obj.type == "MESH" and len(obj.data.uv_layers) > 0


def bake_object_textures(scratch: Scratch, scene, roles, dataset: Path, size: int) -> None:
    """Bake every opaque mesh with UVs whose texture file is missing."""
    todo = [name for name in roles.opaque if has_uv(scene.objects[name])
            and not (dataset / texture_relpath(roles.opaque_index(name))).is_file()]
    if not todo:
        return
    (dataset / contract.OBJECT_TEXTURES_DIR).mkdir(exist_ok=True)
    layer = scene.view_layers.new("ssnrb_bake")
    scratch.on_exit(lambda: scene.view_layers.remove(layer))
    layer[render_modes.MODE_PROPERTY] = float(render_modes.MODE_TARGET_ALBEDO)
    window = bpy.context.window
    if window is not None:
        scratch.set(window, "view_layer", layer)
    image = bpy.data.images.new("ssnrb_bake", size, size, float_buffer=True)
    image.colorspace_settings.is_data = True
    scratch.on_exit(lambda: bpy.data.images.remove(image))
    scratch.set(scene.render, "engine", "CYCLES")
    scratch.set(scene.cycles, "samples", 1)
    scratch.set(scene.render.bake, "margin", 2)
    selected = [o for o in layer.objects if o.select_get(view_layer=layer)]
    active = layer.objects.active
    scratch.on_exit(lambda: [o.select_set(o in selected, view_layer=layer) for o in layer.objects])
    for name in todo:
        obj = scene.objects[name]
        nodes = []
        for slot in obj.material_slots:
            tree = slot.material.node_tree
            node = tree.nodes.new("ShaderNodeTexImage")
            node.image = image
            tree.nodes.active = node
            nodes.append((tree, node))
        for other in layer.objects:
            other.select_set(other == obj, view_layer=layer)
        layer.objects.active = obj
        bpy.ops.object.bake(type="EMIT", margin=2, use_clear=True)
        pixels = np.array(image.pixels[:], dtype=np.float32).reshape(size, size, 4)[::-1]  # row 0 = top (v = 1)
        for tree, node in nodes:
            tree.nodes.remove(node)
        write_exr(dataset / texture_relpath(roles.opaque_index(name)),
                  {f"albedo.{c}": pixels[..., i] for i, c in enumerate(contract.RGB)}, lambda n: False)
    layer.objects.active = active
