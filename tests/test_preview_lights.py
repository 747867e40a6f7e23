"""Lights seen in and through the preview's glass: the ray test against hand-computed rays, and the emitters'
radiance and shape against Cycles rendering the same lights straight to the camera."""

import math

import numpy as np
import pytest

from ssnrb import ensure_registered
from ssnrb.ssnrb_addon.glass_shading import Emitter, emitter_hits


def test_rays_meet_a_rectangle_from_its_lit_side_only_before_what_hides_it():
    # a 2 x 1 rectangle at z = 0 shining up (+z), seen from z = 3
    light = Emitter("rectangle", (0.0, 0.0, 0.0), (5.0, 4.0, 3.0), u=(1.0, 0.0, 0.0), v=(0.0, 0.5, 0.0),
                    facing=(0.0, 0.0, 1.0))
    origins = np.array([[0.0, 0.0, 3.0], [0.9, 0.4, 3.0], [1.1, 0.0, 3.0], [0.0, 0.6, 3.0], [0.0, 0.0, -3.0],
                        [0.0, 0.0, 3.0]])
    directions = np.array([[0.0, 0.0, -1.0]] * 4 + [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    reach = np.array([np.inf] * 5 + [2.5])  # the last ray meets an opaque surface 2.5 along, before the light
    hit, radiance = emitter_hits([light], origins, directions, reach, "glossy")
    assert hit.tolist() == [True, True, False, False, False, False]
    np.testing.assert_allclose(radiance[0], [5.0, 4.0, 3.0])
    assert not radiance[2:].any()
    ellipse = Emitter("ellipse", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), u=(1.0, 0.0, 0.0), v=(0.0, 0.5, 0.0),
                      facing=(0.0, 0.0, 1.0))
    assert emitter_hits([ellipse], origins[:2], directions[:2], reach[:2], "glossy")[0].tolist() == [True, False]
    hidden = Emitter("rectangle", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), u=(1.0, 0.0, 0.0), v=(0.0, 0.5, 0.0),
                     facing=(0.0, 0.0, 1.0), glossy=False)
    assert not emitter_hits([hidden], origins, directions, reach, "glossy")[0].any()
    assert emitter_hits([hidden], origins, directions, reach, "transmission")[0][0]


def test_the_nearest_of_two_emitters_and_a_spot_only_inside_its_cone():
    far = Emitter("sphere", (0.0, 0.0, -5.0), (1.0, 0.0, 0.0), radius=1.0)
    near = Emitter("sphere", (0.0, 0.0, -2.0), (0.0, 1.0, 0.0), radius=0.5)
    origin, down = np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, -1.0]])
    for order in ([far, near], [near, far]):
        hit, radiance = emitter_hits(order, origin, down, np.array([np.inf]), "transmission")
        assert hit[0] and radiance[0].tolist() == [0.0, 1.0, 0.0]
    # a spot pointing away from the viewer (its cone of 60 degrees around -y) shows nothing
    spot = Emitter("sphere", (0.0, 0.0, -2.0), (1.0, 1.0, 1.0), radius=0.5, facing=(0.0, -1.0, 0.0),
                   cos_half=math.cos(math.radians(30)))
    assert not emitter_hits([spot], origin, down, np.array([np.inf]), "glossy")[0].any()
    towards = Emitter("sphere", (0.0, 0.0, -2.0), (1.0, 1.0, 1.0), radius=0.5, facing=(0.0, 0.0, 1.0),
                      cos_half=math.cos(math.radians(30)))
    assert emitter_hits([towards], origin, down, np.array([np.inf]), "glossy")[0].all()


@pytest.fixture(scope="module")
def lights_seen_by_cycles(tmp_path_factory):
    """A stretched, rotated area light, a disk light and a point light of radius 0.3, facing a camera that sees
    them against a black world, rendered by Cycles straight to the camera."""
    import bpy

    from ssnrb.formats.exr import read_exr
    from ssnrb.ssnrb_addon import apply_state
    from ssnrb.ssnrb_addon.preview import scene_emitters

    ensure_registered()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.world = bpy.data.worlds.new("black")
    scene.world.color = (0.0, 0.0, 0.0)
    for node in scene.world.node_tree.nodes if scene.world.node_tree else ():
        if node.type == "BACKGROUND":
            node.inputs["Strength"].default_value = 0.0
    render = scene.render
    render.engine, render.resolution_x, render.resolution_y, render.resolution_percentage = "CYCLES", 48, 48, 100
    scene.cycles.samples, scene.cycles.use_denoising = 4, False
    scene.cycles.pixel_filter_type, scene.cycles.filter_width = "BOX", 0.01
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    camera.location = (0.0, 0.0, 6.0)
    for name, kind, location, settings in (
            ("Panel", "AREA", (-0.9, 0.5, 0.0), {"shape": "RECTANGLE", "size": 1.0, "size_y": 0.5, "energy": 40.0}),
            ("Disk", "AREA", (0.8, 0.6, 0.5), {"shape": "DISK", "size": 0.8, "energy": 20.0}),
            ("Bulb", "POINT", (0.0, -0.9, 0.0), {"shadow_soft_size": 0.3, "energy": 30.0})):
        data = bpy.data.lights.new(name, kind)
        for attribute, value in settings.items():
            setattr(data, attribute, value)
        data.color = (1.0, 0.8, 0.6)
        obj = bpy.data.objects.new(name, data)
        scene.collection.objects.link(obj)
        obj.location = location
        obj.rotation_euler = (math.pi + 0.3, 0.2, 0.4)  # roughly facing the camera (lights shine along -Z)
        obj.scale = (1.2, 0.8, 1.0)
        obj.visible_camera = True
    bpy.context.view_layer.update()
    path = tmp_path_factory.mktemp("lights") / "lights.exr"
    render.image_settings.file_format, render.filepath = "OPEN_EXR", str(path)
    bpy.ops.render.render(write_still=True)
    channels = read_exr(path)
    image = np.stack([next(v for k, v in channels.items() if k.endswith(f".{c}") or k == c) for c in "RGB"], -1)
    return image, scene_emitters(scene), apply_state.camera_record(scene, camera, 48)


def test_emitters_shine_and_sit_where_cycles_draws_the_lights(lights_seen_by_cycles):
    from ssnrb.formats.camera import pixel_rays

    image, emitters, camera = lights_seen_by_cycles
    assert [e.shape for e in emitters] == ["rectangle", "ellipse", "sphere"]
    origins, directions = pixel_rays(np.array(camera["view"]), np.array(camera["projection"]), 48, 48)
    hit, radiance = emitter_hits(emitters, origins.reshape(-1, 3), directions.reshape(-1, 3),
                                 np.full(48 * 48, np.inf), "glossy")
    hit, radiance = hit.reshape(48, 48), radiance.reshape(48, 48, 3)
    drawn = image.max(-1) > 1e-3
    assert hit.sum() > 60

    def shifted(mask):
        return [np.roll(mask, step, axis) for axis in (0, 1) for step in (1, -1)]

    near_edge = np.any(shifted(hit), 0) & ~np.all(shifted(hit), 0)  # within a pixel of an emitter's outline
    mismatched = hit != drawn  # Cycles' 4 samples spread over each pixel: partly covered ones are drawn too
    assert mismatched.sum() < 0.3 * hit.sum() and not (mismatched & ~near_edge).any()
    interior = hit & np.all(shifted(hit), 0)
    ratio = image[interior] / radiance[interior]
    print(f"Cycles / emitter radiance on {interior.sum()} interior pixels: {ratio.min():.3f} .. {ratio.max():.3f}")
    assert interior.sum() > 30 and np.all(np.abs(ratio - 1.0) < 0.03)
