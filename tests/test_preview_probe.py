"""The scene probe in the button's image: where the prior gives up after its path left the glass, the ray is followed
through preview.render_scene_probe's render of the scene around the glass.

The gem template (most of its glass sees rays that leave the screen) at 128 px, in this process's bpy: EEVEE's
preview buffers, the prior with its leaving rays, the probe, and a denoised Cycles render of the same view as the
reference (display images, as bench preview-quality scores them). Its own module: the template replaces the scene
another module's fixture holds.
"""

import numpy as np
import pytest

from blender_scenes import template_preview

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _display_l1(a, b, where):
    from ssnrb.bench.preview_quality import _display

    return float(np.abs(_display(a) - _display(b))[where].mean())


@pytest.fixture(scope="module")
def gem():
    return template_preview("gem", samples=1, compare=False, size=128)


def test_the_scene_probe_follows_a_failed_path_nearer_cycles_than_the_stand_in(gem):
    """Where the prior gave up after its path left the glass (most of the gem template's glass: rays that leave the
    screen), the button follows that ray through the scene probe (preview.render_scene_probe) to the surface it
    meets, nearer Cycles there than the blurred stand-in's lookup; where the path did not leave the glass (total
    internal reflection) the refraction stays the stand-in's. At 128 px (measured: 0.113 against 0.151; at 256 px
    0.093 against 0.162); at 64 px a pixel spans more of the facets' detail than one followed ray shows, and the
    two tie (0.140, 0.136)."""
    from ssnrb.ssnrb_addon.glass_shading import SceneProbe
    from ssnrb.ssnrb_addon.preview import shade_composite

    frame, glass, valid, stand_in, probe = gem["frame"], gem["glass"], gem["valid"], gem["stand_in"], gem["probe"]
    assert isinstance(probe, SceneProbe)
    followed = glass & ~valid & stand_in.left_glass
    assert followed.sum() >= 0.2 * glass.sum()
    args = (frame, gem["points"], valid, gem["optics"])
    through_probe, probe_terms = shade_composite(*args, probe, gem["bounds"], compare=False, stand_in=stand_in)
    blurred, stand_in_terms = shade_composite(*args, gem["world"], gem["bounds"], compare=False, stand_in=stand_in)
    kept = glass & ~followed
    assert np.array_equal(probe_terms["refraction"][kept], stand_in_terms["refraction"][kept])
    probe_l1, stand_in_l1 = (_display_l1(image, gem["reference"], followed) for image in (through_probe, blurred))
    print(f"followed pixels {int(followed.sum())} of {int(glass.sum())}: display L1 through the probe "
          f"{probe_l1:.4f}, blurred stand-in {stand_in_l1:.4f}")
    assert probe_l1 < 0.85 * stand_in_l1
