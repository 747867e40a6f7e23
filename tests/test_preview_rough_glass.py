"""The preview's roughness blur on the frosted template (a pane at roughness 0.3), at 64 px in this process's bpy,
against a denoised Cycles render of the same view (display images, as bench preview-quality scores them)."""

import numpy as np
import pytest

from blender_scenes import template_preview

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_frosted_pane_blurred_by_its_roughness_comes_nearer_cycles(monkeypatch):
    """Measured: display glass L1 0.0233 at the chosen spread (0.875), 0.0419 sharp, 0.0282 at the spread chosen
    before (3, over a one-sample lit image)."""
    from ssnrb.bench.preview_quality import _display
    from ssnrb.ssnrb_addon import glass_shading
    from ssnrb.ssnrb_addon.preview import shade_composite

    case = template_preview("frosted", samples=4, compare=False)
    frame, glass, valid = case["frame"], case["glass"], case["valid"]
    assert [round(g.roughness, 3) for g in case["roles"].glass] == [0.3]
    reference = _display(case["reference"])

    def glass_l1(spread):
        monkeypatch.setattr(glass_shading, "SPREAD_PER_ALPHA", spread)
        image, _ = shade_composite(frame, case["points"], valid, case["optics"], case["world"], case["bounds"],
                                   compare=False, stand_in=case["stand_in"])
        return float(np.abs(_display(image) - reference)[glass].mean())

    spread = glass_shading.SPREAD_PER_ALPHA
    chosen, sharp, before = glass_l1(spread), glass_l1(0.0), glass_l1(3.0)
    print(f"frosted pane, {int(glass.sum())} glass pixels: display L1 {chosen:.4f} at spread {spread}, "
          f"sharp {sharp:.4f}, spread 3 {before:.4f}")
    assert glass.sum() > 300 and chosen < 0.7 * sharp and chosen < 0.9 * before
