"""The export's faster layer layouts: one Cycles layer per glass object renders the same pixels as a layer per
glass side, nothing hidden, and the glass layers ray-cast on the meshes (the default) equal the rendered ones."""

import numpy as np
import pytest
from blender_scenes import write_scene

from ssnrb.formats.camera import pixel_rays
from ssnrb.ssnrb_addon import apply_state, render_modes, roles
from ssnrb.ssnrb_addon.glass_layers import GlassSurfaces, renderer_sample_offset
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
        renderer = FrameRenderer(scratch, scene, found,
                                 RenderJob(RESOLUTION, 2, 1, False, False, glass_surfaces="rendered"), offset)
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
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, found, offset)
        render_modes.instrument_world(scratch, scene)
        tracer = FrameRenderer(scratch, scene, found, RenderJob(RESOLUTION, 2, 1, False, False,
                                                                glass_surfaces="traced"), offset)
        traced = tracer.decode(tracer.render_data())
        layer_names = list(tracer.layers)
        camera = apply_state.camera_record(scene, found.camera, RESOLUTION)
    return {"fast": fast, "plain": plain, "glass": found.glass, "decoded": decoded, "traced": traced,
            "traced_layer_names": layer_names, "camera": camera, "visibility": (visibility, visibility_after)}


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


def test_traced_glass_layers_equal_the_rendered_ones(renders):
    """Same surfaces, same pixels: coverage and sides exactly, points and normals to float precision, all on the
    rays through the point of each pixel where Cycles' one data sample lands (its box filter, 0.01 px wide at the
    least, puts it a little off the centre, the same in every pixel: read from the opaque layer's positions). Rays
    through the exact centres miss Cycles' points by 1e-4 here, through a pixel corner or with flat normals by 1e-2
    and more."""
    rendered, traced, fast = renders["decoded"], renders["traced"], renders["fast"]
    assert not any(name.startswith("glass") for name in renders["traced_layer_names"])  # no view layer per object
    assert sorted(n for n in rendered if n.startswith("glass")) == sorted(n for n in traced if n.startswith("glass"))
    offset = renderer_sample_offset(np.stack([fast[f"opaque.Position.{axis}"] for axis in "XYZ"], axis=-1),
                                    fast["opaque.Combined.A"] > 0.5, renders["camera"])
    print(f"Cycles' data sample: {offset[0]:+.5f}, {offset[1]:+.5f} px from the pixel centre")
    assert 0 < max(abs(offset[0]), abs(offset[1])) < 0.01
    origins, directions = pixel_rays(np.array(renders["camera"]["view"]), np.array(renders["camera"]["projection"]),
                                     RESOLUTION, RESOLUTION, offset)
    for glass in renders["glass"]:
        prefix = f"glass{glass.slot}"
        covered = rendered[f"{prefix}.coverage"] > 0.5
        assert covered.sum() > 20
        np.testing.assert_array_equal(traced[f"{prefix}.coverage"], rendered[f"{prefix}.coverage"])
        np.testing.assert_array_equal(traced[f"{prefix}.ior"], rendered[f"{prefix}.ior"])
        for side in ("front", "back"):
            def stacked(frame, quantity):
                return np.stack([frame[f"{prefix}.{side}.{quantity}.{axis}"] for axis in "xyz"], axis=-1)

            seen = np.abs(stacked(rendered, "position")).sum(-1) > 0
            np.testing.assert_array_equal(np.abs(stacked(traced, "position")).sum(-1) > 0, seen)
            def off_ray(points):  # distance from each seen pixel's centre ray
                along = points - origins[seen]
                return np.linalg.norm(along - (along * directions[seen]).sum(-1, keepdims=True) * directions[seen], axis=-1)

            points, cycles_points = stacked(traced, "position")[seen], stacked(rendered, "position")[seen]
            position_error = np.linalg.norm(points - cycles_points, axis=-1)
            normal_error = np.linalg.norm(stacked(traced, "normal")[seen] - stacked(rendered, "normal")[seen], axis=-1)
            print(f"{prefix} {side}: off the rays {off_ray(points).max():.1e} (traced), "
                  f"{off_ray(cycles_points).max():.1e} (Cycles); position error median {np.median(position_error):.1e}, "
                  f"max {position_error.max():.1e}; normal error max {normal_error.max():.1e}")
            # measured: off the rays 8e-8 / 2e-6, positions 5e-7 (median) and 4e-6 apart, normals 6e-6
            assert off_ray(points).max() < 1e-6 and off_ray(cycles_points).max() < 1e-5
            assert np.median(position_error) < 2e-6 and position_error.max() < 2e-5
            assert normal_error.max() < 2e-5


def test_kept_glass_surfaces_follow_a_moved_object(renders):
    """A glass object that has not changed keeps its BVH from frame to frame; one that moved gets a new one, and
    the layers are then those of a fresh trace."""
    import bpy

    scene = bpy.context.scene
    found = roles.gather_roles(scene)
    camera = apply_state.camera_record(scene, found.camera, RESOLUTION)
    surfaces = GlassSurfaces(scene, found)
    before = surfaces.layers(camera, RESOLUTION, RESOLUTION)
    trees = [surfaces._tree(glass.slot) for glass in found.glass]
    moved = scene.objects[found.glass[-1].name]
    start = moved.location.copy()
    try:
        moved.location.x += 0.1
        bpy.context.view_layer.update()
        after = surfaces.layers(camera, RESOLUTION, RESOLUTION)
        fresh = GlassSurfaces(scene, found).layers(camera, RESOLUTION, RESOLUTION)
        assert surfaces._tree(found.glass[0].slot) is trees[0]
        assert surfaces._tree(found.glass[-1].slot) is not trees[-1]
    finally:
        moved.location = start
        bpy.context.view_layer.update()
    for name in fresh:
        np.testing.assert_array_equal(after[name], fresh[name], err_msg=name)
    prefix = f"glass{found.glass[-1].slot}"
    assert not np.array_equal(after[f"{prefix}.coverage"], before[f"{prefix}.coverage"])


def test_traced_peels_are_the_packed_per_object_layers(renders):
    """GlassSurfaces.layers(as_peels=True), which the preview takes (no layer per object at any size), equals the
    per-object layers packed by formats/glass_peels.pack, channel for channel."""
    import bpy

    from ssnrb.formats import glass_peels

    scene = bpy.context.scene
    found = roles.gather_roles(scene)
    camera = apply_state.camera_record(scene, found.camera, RESOLUTION)
    surfaces = GlassSurfaces(scene, found)
    per_object = surfaces.layers(camera, RESOLUTION, RESOLUTION, (0.01, -0.02))
    peels = surfaces.layers(camera, RESOLUTION, RESOLUTION, (0.01, -0.02), as_peels=True)
    packed = glass_peels.pack(per_object, [glass.slot for glass in found.glass], np.asarray(camera["view"]))
    assert glass_peels.peel_count(peels) >= 1 and set(peels) == set(packed)
    for name, values in packed.items():
        np.testing.assert_array_equal(peels[name], values, err_msg=name)
