"""The compositor that shows EEVEE, SSNRB or Cycles (a node group in 5.0, the scene's tree in 4.5)."""

from __future__ import annotations

from . import blender_compat

TREE_NAME = "SSNRB Preview"


def _find(tree, name):
    return tree.nodes.get(name)


def build_compositor(scene, refraction_image, cycles_image=None):
    """Render Layers -> Alpha Over (SSNRB refraction, alpha = its glass mask) -> the output.

    -> the tree, or None where Blender 4.5's one scene compositor already holds the artist's
    nodes (left alone; the preview is still the image *SSNRB Preview*).
    """
    tree = blender_compat.preview_compositor_tree(scene, TREE_NAME)
    if tree is None:
        return None
    tree.nodes.clear()
    nodes = tree.nodes
    layers = nodes.new("CompositorNodeRLayers")
    layers.name = "EEVEE"
    refraction = nodes.new("CompositorNodeImage")
    refraction.name, refraction.image = "SSNRB refraction", refraction_image
    over = nodes.new("CompositorNodeAlphaOver")
    over.name = "SSNRB"
    background, foreground = blender_compat.alpha_over_inputs(over)
    tree.links.new(layers.outputs["Image"], background)
    tree.links.new(refraction.outputs["Image"], foreground)
    if cycles_image is not None:
        cycles = nodes.new("CompositorNodeImage")
        cycles.name, cycles.image = "Cycles", cycles_image
    output = blender_compat.new_output_node(tree)
    output.name = "Output"
    blender_compat.use_compositor_tree(scene, tree)
    apply_preview_mode(scene)
    return tree


def apply_preview_mode(scene) -> None:
    """Connect the output to the source the SSNRB 'Show' switch names."""
    tree = blender_compat.scene_compositor_tree(scene)
    if tree is None or _find(tree, "SSNRB") is None or _find(tree, "Output") is None:
        return
    sources = {"EEVEE": ("EEVEE", "Image"), "SSNRB": ("SSNRB", "Image"), "CYCLES": ("Cycles", "Image")}
    node_name, socket = sources[scene.ssnrb.preview_mode]
    node = _find(tree, node_name) or _find(tree, "SSNRB")
    output = _find(tree, "Output")
    for link in list(output.inputs[0].links):
        tree.links.remove(link)
    tree.links.new(node.outputs[socket], output.inputs[0])
