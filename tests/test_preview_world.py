"""The preview's world map and frame size, in this process's bpy (Cycles renders the world; no network)."""

import numpy as np
import pytest

from ssnrb import ensure_registered


@pytest.fixture(scope="module")
def bpy_scene():
    import bpy

    ensure_registered()
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def test_the_rendered_world_map_returns_each_directions_own_colour(bpy_scene):
    """A world whose colour codes its direction (0.5 + 0.5 d), rendered into the map and read back along
    directions all round: the map's equirectangular convention is Cycles' own."""
    import bpy

    from ssnrb.ssnrb_addon.preview import world_environment

    world = bpy.data.worlds.new("direction_coded")
    tree = world.node_tree
    coordinates = tree.nodes.new("ShaderNodeTexCoord")
    coded = tree.nodes.new("ShaderNodeVectorMath")
    coded.operation = "MULTIPLY_ADD"
    tree.links.new(coordinates.outputs["Generated"], coded.inputs[0])
    coded.inputs[1].default_value = coded.inputs[2].default_value = (0.5, 0.5, 0.5)
    tree.links.new(coded.outputs[0], tree.nodes["Background"].inputs["Color"])
    bpy_scene.world = world
    environment = world_environment(bpy_scene, width=64, samples=16)
    assert environment.image is not None and environment.image.shape == (32, 64, 3)
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(400, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    decoded = environment(directions) * 2.0 - 1.0
    error = np.degrees(np.arccos(np.clip(np.sum(decoded / np.linalg.norm(decoded, axis=1, keepdims=True)
                                                * directions, axis=1), -1, 1)))
    # a 64 x 32 map's texel spans 5.6 degrees; a mirrored or rotated convention would be off by tens of degrees
    print(f"direction error: median {np.median(error):.2f}, 95th percentile {np.percentile(error, 95):.2f} degrees")
    assert np.median(error) < 3.0 and np.percentile(error, 95) < 8.0
    assert bpy_scene.camera is None and len(bpy.data.cameras) == 0  # its scratch camera is gone
    # kept while the world is unchanged; a changed node value renders it anew
    assert world_environment(bpy_scene, width=64, samples=16) is environment
    coded.inputs[2].default_value = (0.4, 0.5, 0.5)
    shifted = world_environment(bpy_scene, width=64, samples=16)
    assert shifted is not environment
    np.testing.assert_allclose(shifted.image[..., 0], environment.image[..., 0] - 0.1, atol=2e-3)


def test_a_uniform_world_is_its_colour_times_strength(bpy_scene):
    import bpy

    from ssnrb.ssnrb_addon.preview import world_environment

    world = bpy.data.worlds.new("sky")
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (0.3, 0.5, 0.9, 1)
    background.inputs["Strength"].default_value = 2.0
    bpy_scene.world = world
    environment = world_environment(bpy_scene)
    assert environment.image is None
    np.testing.assert_allclose(environment(np.array([[0.0, 0.0, 1.0]])), [[0.6, 1.0, 1.8]], rtol=1e-6)


def test_the_preview_keeps_the_renders_aspect(bpy_scene):
    from ssnrb.ssnrb_addon.preview import preview_size

    render = bpy_scene.render
    render.resolution_x, render.resolution_y, render.resolution_percentage = 1920, 1080, 50
    bpy_scene.ssnrb.preview_resolution = 0
    assert preview_size(bpy_scene) == (960, 540)
    assert preview_size(bpy_scene, 256) == (256, 144)
    render.resolution_x, render.resolution_y = 600, 800
    assert preview_size(bpy_scene, 100) == (75, 100)
