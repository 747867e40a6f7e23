"""The compositor node group that shows EEVEE, SSNRB or Cycles (Blender 5.0 node groups)."""

from __future__ import annotations

import bpy

TREE_NAME = "SSNRB Preview"


def _find(tree, name):
    return tree.nodes.get(name)


def build_compositor(scene, refraction_image, cycles_image=None):
    """Render Layers -> Alpha Over (SSNRB refraction, alpha = its glass mask) -> Group Output."""
    tree = bpy.data.node_groups.get(TREE_NAME)
    if tree is None:
        tree = bpy.data.node_groups.new(TREE_NAME, "CompositorNodeTree")
        tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    tree.nodes.clear()
    nodes = tree.nodes
    layers = nodes.new("CompositorNodeRLayers")
    layers.name = "EEVEE"
    refraction = nodes.new("CompositorNodeImage")
    refraction.name, refraction.image = "SSNRB refraction", refraction_image
    over = nodes.new("CompositorNodeAlphaOver")
    over.name = "SSNRB"
    tree.links.new(layers.outputs["Image"], over.inputs["Background"])
    tree.links.new(refraction.outputs["Image"], over.inputs["Foreground"])
    if cycles_image is not None:
        cycles = nodes.new("CompositorNodeImage")
        cycles.name, cycles.image = "Cycles", cycles_image
    output = nodes.new("NodeGroupOutput")
    output.name = "Output"
    scene.compositing_node_group = tree
    scene.render.use_compositing = True
    apply_preview_mode(scene)
    return tree


def apply_preview_mode(scene) -> None:
    """Connect the output to the source the SSNRB 'Show' switch names."""
    tree = scene.compositing_node_group
    if tree is None or tree.name != TREE_NAME or _find(tree, "Output") is None:
        return
    sources = {"EEVEE": ("EEVEE", "Image"), "SSNRB": ("SSNRB", "Image"), "CYCLES": ("Cycles", "Image")}
    node_name, socket = sources[scene.ssnrb.preview_mode]
    node = _find(tree, node_name) or _find(tree, "SSNRB")
    output = _find(tree, "Output")
    for link in list(output.inputs[0].links):
        tree.links.remove(link)
    tree.links.new(node.outputs[socket], output.inputs[0])
