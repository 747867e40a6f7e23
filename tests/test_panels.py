"""Every panel's draw() runs against the registered properties, with and without roles set."""

import bpy
import numpy as np
import pytest
from blender_scenes import write_scene
from panel_recording import Context, RecordingLayout

from ssnrb.panels import CLASSES as PANEL_CLASSES
from ssnrb import ensure_registered


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    ensure_registered()
    write_scene(tmp_path_factory.mktemp("panels") / "scene.blend", orbit=True)
    return bpy.context.scene


@pytest.mark.parametrize("with_roles", [True, False])
def test_every_panel_draws(scene, with_roles):
    if not with_roles:
        for obj in scene.objects:
            obj.ssnrb.role = "OPAQUE"
            obj.ssnrb.movable = False
        scene.ssnrb.camera_mode = "FIXED"
    else:
        glass = scene.objects["GlassSphere"]
        glass.ssnrb.movable = True
        glass.ssnrb.use_ior_override = True
        scene.objects["Key"].ssnrb.variable_light = True
    bpy.context.window_manager.ssnrb_job.running = with_roles  # both halves of the training panel
    panels = [cls for cls in PANEL_CLASSES if issubclass(cls, bpy.types.Panel)]
    for obj in (scene.objects["GlassSphere"], scene.objects["Key"], scene.objects["Floor"]):
        for panel in panels:
            drawn = []
            fake = type("PanelSelf", (), {"layout": RecordingLayout(drawn)})()
            context = Context(obj)
            if hasattr(panel, "poll") and not panel.poll(context):
                continue
            panel.draw(fake, context)
            assert drawn, f"{panel.__name__} drew nothing"
    bpy.context.window_manager.ssnrb_job.running = False


def test_viewport_ranges_outline_what_varies(scene):
    import math

    from ssnrb.ssnrb_addon.viewport_ranges import range_segments

    glass = scene.objects["GlassSphere"]
    glass.ssnrb.movable = True
    glass.ssnrb.location_min, glass.ssnrb.location_max = (-0.5, -0.2, 0.0), (0.5, 0.2, 0.3)
    scene.ssnrb.camera_mode = "ORBIT"
    scene.ssnrb.camera_target = (0, 0, 0)
    scene.ssnrb.radius_min, scene.ssnrb.radius_max = 5.0, 6.0
    segments = range_segments(scene)
    points = segments.reshape(-1, 3)
    box = points[np.all(np.abs(points - np.array(glass.location)) <= np.array([0.5, 0.2, 0.3]) + 1e-6, axis=1)]
    assert len(box) >= 24, "the location box's 12 edges"
    radii = np.linalg.norm(points, axis=1)
    assert radii.max() == pytest.approx(6.0)
    assert math.isclose(np.linalg.norm(points, axis=1)[np.linalg.norm(points, axis=1) > 4.9].min(), 5.0,
                        rel_tol=1e-9)
