"""The few Blender API differences between 4.5 LTS and 5.0, in one place.

Everything else in the add-on is written against the API both versions share. Checked in
bpy 4.5.17 and 5.0.1: 5.0 picks multilayer EXR with ``image_settings.media_type`` (4.5 has
no media_type: ``file_format = 'OPEN_EXR_MULTILAYER'``); 5.0's compositor is a node group
assigned to ``scene.compositing_node_group`` ending in a Group Output, 4.5's is the scene's
own embedded ``scene.node_tree`` (``scene.use_nodes``) ending in a Composite node, and its
Alpha Over inputs have no Background/Foreground names; EEVEE's
engine id is BLENDER_EEVEE in 5.0 and BLENDER_EEVEE_NEXT in 4.2-4.5; 4.5 writes one EXR part
with short pass names (DiffDir, IndexOB, ...) where 5.0 writes a part per pass with the names
the UI shows (Diffuse Direct, Object Index, ...).
"""

from __future__ import annotations

import bpy

BLENDER_5 = bpy.app.version >= (5, 0, 0)
EEVEE_ENGINE = "BLENDER_EEVEE" if BLENDER_5 else "BLENDER_EEVEE_NEXT"


def set_multilayer_exr(setter, image_settings) -> None:
    """Render output = multilayer OpenEXR; ``setter(owner, name, value)`` records what it changes."""
    if BLENDER_5:
        setter(image_settings, "media_type", "MULTI_LAYER_IMAGE")
    else:
        setter(image_settings, "file_format", "OPEN_EXR_MULTILAYER")


def set_single_layer_exr(setter, image_settings) -> None:
    """Render output = a plain (single-layer) OpenEXR; ``setter(owner, name, value)`` records what it changes."""
    if BLENDER_5:
        setter(image_settings, "media_type", "IMAGE")
    setter(image_settings, "file_format", "OPEN_EXR")


def set_video_output(render) -> None:
    """Render output = an H.264 MPEG-4 video (5.0 names the video media type; 4.5 sets FFMPEG directly)."""
    if BLENDER_5:
        render.image_settings.media_type = "VIDEO"
    render.image_settings.file_format = "FFMPEG"
    render.ffmpeg.format, render.ffmpeg.codec = "MPEG4", "H264"


def preview_compositor_tree(scene, name: str):
    """The node tree the preview builds its compositor in, or None where that would overwrite
    the artist's own compositing (4.5: the scene's one embedded tree, already in use).

    5.0: a node group of its own (the scene's previous group stays in bpy.data).
    """
    if BLENDER_5:
        tree = bpy.data.node_groups.get(name)
        if tree is None:
            tree = bpy.data.node_groups.new(name, "CompositorNodeTree")
            tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        return tree
    tree = scene.node_tree
    ours = tree is not None and tree.nodes.get("SSNRB") is not None
    if scene.use_nodes and tree is not None and len(tree.nodes) and not ours:
        return None
    scene.use_nodes = True
    return scene.node_tree


def new_output_node(tree):
    """The node whose input is the composite image."""
    return tree.nodes.new("NodeGroupOutput" if BLENDER_5 else "CompositorNodeComposite")


def alpha_over_inputs(node):
    """(background, foreground) sockets of an Alpha Over node (4.5: unnamed Image inputs 1 and 2)."""
    if BLENDER_5:
        return node.inputs["Background"], node.inputs["Foreground"]
    return node.inputs[1], node.inputs[2]


def use_compositor_tree(scene, tree) -> None:
    if BLENDER_5:
        scene.compositing_node_group = tree
    scene.render.use_compositing = True


def scene_compositor_tree(scene):
    """The compositor tree the scene renders with (None if it has none)."""
    if BLENDER_5:
        return scene.compositing_node_group
    return scene.node_tree if scene.use_nodes else None


# 4.5's EXR pass names -> 5.0's (the names the rest of the add-on uses)
_PASS_NAMES_4 = {"IndexOB": "Object Index", "IndexMA": "Material Index", "DiffDir": "Diffuse Direct",
                 "DiffInd": "Diffuse Indirect", "DiffCol": "Diffuse Color", "GlossDir": "Glossy Direct",
                 "GlossInd": "Glossy Indirect", "GlossCol": "Glossy Color", "TransDir": "Transmission Direct",
                 "TransInd": "Transmission Indirect", "TransCol": "Transmission Color",
                 "VolumeDir": "Volume Direct", "VolumeInd": "Volume Indirect", "Emit": "Emission",
                 "Env": "Environment", "AO": "Ambient Occlusion"}


def canonical_channels(channels: dict) -> dict:
    """Render EXR channels ``layer.pass.component`` under 5.0's pass names, whichever Blender wrote them."""
    if BLENDER_5:
        return channels
    renamed = {}
    for name, values in channels.items():
        parts = name.split(".")
        if len(parts) >= 3 and parts[-2] in _PASS_NAMES_4:
            parts[-2] = _PASS_NAMES_4[parts[-2]]
        renamed[".".join(parts)] = values
    return renamed
