"""The preview's roughness blur on the frosted template (a pane at roughness 0.3), at 64 px in this process's bpy,
against a denoised Cycles render of the same view (display images, as bench preview-quality scores them)."""

import numpy as np
import pytest

from ssnrb import ensure_registered

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_frosted_pane_blurred_by_its_roughness_comes_nearer_cycles(monkeypatch):
    """Measured: display glass L1 0.0233 at the chosen spread (0.875), 0.0419 sharp, 0.0282 at the spread chosen
    before (3, over a one-sample lit image)."""
    import bpy

    from ssnrb.bench.preview_quality import _display
    from ssnrb.formats.frames import SceneBounds
    from ssnrb.image_space.analytic_prior import prior_channels_and_stand_in
    from ssnrb.ssnrb_addon import glass_shading, roles as roles_module
    from ssnrb.ssnrb_addon.preview import (StandIn, glass_optics, preview_size, render_cycles_reference,
                                          render_preview_frame, shade_composite, world_environment)
    from ssnrb.ssnrb_addon.scenes.builtin import build_template

    ensure_registered()
    build_template("frosted")
    scene = bpy.context.scene
    roles = roles_module.gather_roles(scene)
    assert [round(g.roughness, 3) for g in roles.glass] == [0.3]
    box = roles_module.scene_bounds(scene, roles)
    bounds = SceneBounds(tuple(box["min"]), tuple(box["max"]))
    size = preview_size(scene, 64)
    frame = render_preview_frame(scene, roles, bounds, size, 4, False)
    prior, stand_in = prior_channels_and_stand_in(frame.inputs, bounds)
    glass = frame.inputs["glass_mask"][0] > 0.5
    valid = (prior[0, 5] > 0.5) & glass
    reference = _display(render_cycles_reference(scene, roles, size, 64, denoise=True))

    def glass_l1(spread):
        monkeypatch.setattr(glass_shading, "SPREAD_PER_ALPHA", spread)
        image, _ = shade_composite(frame, bounds.denormalise(prior[0, 0:3]), valid, glass_optics(roles),
                                   world_environment(scene), bounds, compare=False,
                                   stand_in=StandIn.of(prior[0], stand_in[0]))
        return float(np.abs(_display(image) - reference)[glass].mean())

    spread = glass_shading.SPREAD_PER_ALPHA
    chosen, sharp, before = glass_l1(spread), glass_l1(0.0), glass_l1(3.0)
    print(f"frosted pane, {int(glass.sum())} glass pixels: display L1 {chosen:.4f} at spread {spread}, "
          f"sharp {sharp:.4f}, spread 3 {before:.4f}")
    assert glass.sum() > 300 and chosen < 0.7 * sharp and chosen < 0.9 * before
