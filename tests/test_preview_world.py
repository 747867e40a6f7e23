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


def test_the_scene_probe_sees_the_room_from_the_glass_centre_with_the_glass_hidden(bpy_scene):
    """Cycles' probe (preview.render_scene_probe) of a cube room of side 4, open at the top under a blue world, whose
    walls emit a colour coding their point (0.5 + p / 8), from the centre of a small glass cube off the room's
    centre: each texel's distance is the room's along its direction, its colour decodes to the point, the glass
    does not show, and the scene is as it was after."""
    from types import SimpleNamespace

    import bmesh
    import bpy

    from probe_room import equirect_directions, room_exit
    from ssnrb.ssnrb_addon.glass_shading import SceneProbe
    from ssnrb.ssnrb_addon.preview import render_scene_probe, world_environment

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("blue")
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.1, 0.2, 0.9, 1)
    scene.world = world
    mesh = bpy.data.meshes.new("room")
    shape = bmesh.new()
    bmesh.ops.create_cube(shape, size=4.0)
    bmesh.ops.delete(shape, geom=[f for f in shape.faces if f.calc_center_median().z > 1.9], context="FACES")
    shape.to_mesh(mesh)
    room = bpy.data.objects.new("room", mesh)
    scene.collection.objects.link(room)
    material = bpy.data.materials.new("coded")
    tree = material.node_tree
    coordinates, coded = tree.nodes.new("ShaderNodeTexCoord"), tree.nodes.new("ShaderNodeVectorMath")
    coded.operation = "MULTIPLY_ADD"
    coded.inputs[1].default_value, coded.inputs[2].default_value = (0.125,) * 3, (0.5,) * 3
    emission = tree.nodes.new("ShaderNodeEmission")
    tree.links.new(coordinates.outputs["Object"], coded.inputs[0])
    tree.links.new(coded.outputs[0], emission.inputs["Color"])
    tree.links.new(emission.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    mesh.materials.append(material)
    glass_mesh = bpy.data.meshes.new("glass")
    shape = bmesh.new()
    bmesh.ops.create_cube(shape, size=0.2)
    shape.to_mesh(glass_mesh)
    glass = bpy.data.objects.new("glass", glass_mesh)
    glass.location = (0.5, 0.2, -0.3)
    scene.collection.objects.link(glass)
    view = bpy.data.objects.new("view", bpy.data.cameras.new("view"))
    scene.collection.objects.link(view)
    scene.camera = view
    bpy.context.view_layer.update()
    engine, resolution = scene.render.engine, (scene.render.resolution_x, scene.render.resolution_y)
    objects, materials = sorted(bpy.data.objects.keys()), sorted(bpy.data.materials.keys())

    probe = render_scene_probe(scene, SimpleNamespace(glass=[SimpleNamespace(name="glass")]),
                               world_environment(scene), width=128, samples=4)
    assert isinstance(probe, SceneProbe) and probe.image.shape == (64, 128, 3) and probe.distance.shape == (64, 128)
    np.testing.assert_allclose(probe.centre, (0.5, 0.2, -0.3), atol=1e-5)
    towards = equirect_directions(64, 128)
    points, top = room_exit(np.broadcast_to(probe.centre.astype(np.float64), towards.shape), towards)
    walls = ~top
    relative = np.abs(probe.distance[walls] / np.linalg.norm(points[walls] - probe.centre, axis=-1) - 1)
    decoded = np.linalg.norm((probe.image[walls] - 0.5) * 8 - points[walls], axis=-1)
    print(f"distance error: median {np.median(relative):.4f}, 95th percentile {np.percentile(relative, 95):.4f}; "
          f"decoded point error median {np.median(decoded):.4f}; top texels that see the world "
          f"{np.mean(np.isinf(probe.distance[top])):.3f}")
    assert np.median(relative) < 0.01 and np.percentile(relative, 95) < 0.1
    assert np.median(decoded) < 0.05
    assert np.mean(np.isinf(probe.distance[top])) > 0.9
    assert np.isfinite(probe.distance).any() and probe.distance[np.isfinite(probe.distance)].min() > 1.0  # no glass
    assert scene.camera == view and len(bpy.data.cameras) == 1 and not glass.hide_render  # the user's, no copy
    assert sorted(bpy.data.objects.keys()) == objects and sorted(bpy.data.materials.keys()) == materials
    assert not scene.view_layers[0].use_pass_position and scene.render.engine == engine
    assert (scene.render.resolution_x, scene.render.resolution_y) == resolution


def test_scratch_gives_back_the_data_blocks_themselves(bpy_scene):
    """A data-block or struct swapped in by Scratch comes back as the very one it replaced (a copy would add
    World.001 to the user's file and put it in the scene); a mathutils value comes back as its value then."""
    import bpy

    from ssnrb.ssnrb_addon.scratch import Scratch

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.world = world = bpy.data.worlds.new("mine")
    thing = bpy.data.objects.new("thing", bpy.data.meshes.new("thing"))
    scene.collection.objects.link(thing)
    thing.data.materials.append(material := bpy.data.materials.new("mine"))
    with Scratch() as scratch:
        scratch.set(scene, "world", bpy.data.worlds.new("temporary"))
        scratch.set(thing.material_slots[0], "material", bpy.data.materials.new("temporary"))
        scratch.set(thing, "location", (1.0, 2.0, 3.0))
        thing.location.x = 9.0  # a live vector: the value kept is the one before
    assert scene.world == world and thing.material_slots[0].material == material
    assert sorted(bpy.data.worlds.keys()) == ["mine", "temporary"] and len(bpy.data.materials) == 2
    assert tuple(thing.location) == (0.0, 0.0, 0.0)
