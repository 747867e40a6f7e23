"""The export's faster layer layout renders the same pixels as a layer per glass side, nothing hidden."""

import numpy as np
import pytest
from blender_scenes import write_scene

from ssnrb.ssnrb_addon import render_modes, roles
from ssnrb.ssnrb_addon.render import DATA_PASSES, FrameRenderer, RenderJob, _new_layer
from ssnrb.ssnrb_addon.scratch import Scratch

RESOLUTION = 32


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    import bpy

    write_scene(tmp_path_factory.mktemp("layers") / "scene.blend", orbit=True)
    scene = bpy.context.scene
    found = roles.gather_roles(scene)
    offset = [10.0, 10.0, 10.0]
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, found, offset)
        render_modes.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, found, RenderJob(RESOLUTION, 2, 1, False, False), offset)
        per_side = []
        for glass in found.glass:
            for side, mode in (("front", render_modes.MODE_GLASS_FRONT), ("back", render_modes.MODE_GLASS_BACK)):
                name = f"glass{glass.slot}_{side}"
                renderer.layers[name] = _new_layer(scratch, scene, name, mode, slot=glass.slot, passes=DATA_PASSES)
                per_side.append(name)
        visibility = [o.visible_camera for o in scene.objects]
        fast = {**renderer.render_data(), **renderer.render_screen()}
        visibility_after = [o.visible_camera for o in scene.objects]
        main = [n for n in renderer.data_layers if n not in renderer.glass_layers]
        plain = renderer._render(main + per_side, RESOLUTION, "plain")
        plain.update(renderer._render(["screen"], RESOLUTION * 2, "plain_screen"))
        decoded = renderer.decode(fast)
    return {"fast": fast, "plain": plain, "glass": found.glass, "decoded": decoded,
            "visibility": (visibility, visibility_after)}


def test_one_layer_per_glass_object_holds_both_sides_exactly(renders):
    fast, plain = renders["fast"], renders["plain"]
    for glass in renders["glass"]:
        merged, front, back = f"glass{glass.slot}", f"glass{glass.slot}_front", f"glass{glass.slot}_back"
        covered = plain[f"{front}.Combined.A"] > 0.5
        assert covered.sum() > 20  # the glass is in view
        np.testing.assert_array_equal(fast[f"{merged}.{render_modes.AOV_FRONT_COVERAGE}.X"] > 0.5, covered)
        for axis, channel in zip("XYZ", "RGB"):
            np.testing.assert_array_equal(fast[f"{merged}.{render_modes.AOV_FRONT_POSITION}.{channel}"][covered],
                                          plain[f"{front}.Position.{axis}"][covered])
            # the Normal pass re-normalises the shading normal, the AOV passes it as it is: 1 float32 ulp apart
            np.testing.assert_allclose(fast[f"{merged}.{render_modes.AOV_FRONT_NORMAL}.{channel}"][covered],
                                       plain[f"{front}.Normal.{axis}"][covered], rtol=0, atol=2e-7)
            np.testing.assert_array_equal(fast[f"{merged}.Position.{axis}"], plain[f"{back}.Position.{axis}"])
            np.testing.assert_array_equal(fast[f"{merged}.Normal.{axis}"], plain[f"{back}.Normal.{axis}"])
        np.testing.assert_array_equal(fast[f"{merged}.Combined.A"], plain[f"{back}.Combined.A"])
        assert renders["decoded"][f"glass{glass.slot}.coverage"].sum() == covered.sum()


def test_hiding_see_through_objects_changes_no_pixel_and_is_undone(renders):
    fast, plain = renders["fast"], renders["plain"]
    shared = [name for name in fast if not name.startswith("glass")]
    assert any(name.startswith("screen.") for name in shared) and any(name.startswith("opaque.") for name in shared)
    for name in shared:
        np.testing.assert_array_equal(fast[name], plain[name], err_msg=name)
    before, after = renders["visibility"]
    assert before == after
