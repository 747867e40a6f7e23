"""What the preview shows inside the glass where the prior has no point, with and without its EEVEE comparison.

The bunny template (the prior fails on about a fifth of its glass pixels: rays that pass behind an opaque surface
or leave the screen) at 64 px, in this process's bpy: EEVEE's preview buffers, the prior, and a denoised Cycles
render of the same view as the reference (display images, as bench preview-quality scores them).
"""

import numpy as np
import pytest

from blender_scenes import template_preview

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bunny():
    return template_preview("bunny", samples=1, compare=True)


def _display_l1(a, b, where):
    from ssnrb.bench.preview_quality import _display

    return float(np.abs(_display(a) - _display(b))[where].mean())


def test_without_the_comparison_the_prior_s_stand_in_is_looked_up_blurred_where_it_fails(bunny):
    """Where the prior gave up, the shaded lookup at its stand-in point blurred by why it gave up (StandIn); nearer
    Cycles there than unblurred, and than the world along the exit direction (what a closed room's glass never
    shows), the rule before."""
    from ssnrb.ssnrb_addon.glass_shading import STAND_IN_SIGMA
    from ssnrb.ssnrb_addon.preview import StandIn, shade_composite, shade_glass

    frame, glass, valid, stand_in, prior = bunny["frame"], bunny["glass"], bunny["valid"], bunny["stand_in"], \
        bunny["prior"]
    failed = glass & ~valid
    assert glass.sum() > 100 and failed.sum() >= 0.05 * glass.sum()
    height = glass.shape[0]
    for channel, reason in ((6, "off_screen"), (7, "no_hit"), (8, "tir")):  # formats/refraction_prior.PRIOR_LAYOUT
        assert np.all(stand_in.sigma[prior[channel] > 0.5] == np.float32(STAND_IN_SIGMA[reason] * height))
    assert np.all(stand_in.sigma[valid] == 0)
    args = (frame, bunny["points"], valid, bunny["optics"], bunny["world"], bunny["bounds"])
    lit_only, _ = shade_composite(*args, compare=False, stand_in=stand_in)
    # where it fails: the shaded lookup at the stand-in, blurred; elsewhere the prior's own point; outside: the lit
    # image
    shade = (frame.gbuffer, frame.inputs, frame.camera)
    at_stand_in = shade_glass(*shade, stand_in.points, frame.images["lit"], bunny["optics"], bunny["world"],
                              bunny["bounds"], lights=frame.lights, blur_floor=stand_in.sigma)["glass"]
    assert np.allclose(lit_only[failed], at_stand_in[failed], atol=1e-5)
    at_points = shade_glass(*shade, bunny["points"], frame.images["lit"], bunny["optics"], bunny["world"],
                            bunny["bounds"], lights=frame.lights)["glass"]
    assert np.allclose(lit_only[valid], at_points[valid], atol=1e-5)
    assert np.array_equal(lit_only[~glass], frame.images["lit"][~glass])
    world_variant, _ = shade_composite(*args, compare=False)
    sharp, _ = shade_composite(*args, compare=False, stand_in=StandIn(stand_in.points, np.zeros_like(stand_in.sigma)))
    reference = bunny["reference"]
    shown_l1, sharp_l1, world_l1 = (_display_l1(image, reference, failed) for image in (lit_only, sharp,
                                                                                        world_variant))
    print(f"failed pixels {int(failed.sum())} of {int(glass.sum())}: display L1 stand-in blurred {shown_l1:.4f}, "
          f"sharp {sharp_l1:.4f}, world {world_l1:.4f}")
    assert shown_l1 < 0.9 * world_l1 and shown_l1 < 0.97 * sharp_l1


def test_the_shading_on_two_threads_is_the_shading_on_one(bunny, monkeypatch):
    """A large frame's refracted lookup and mirrored rays are shaded on two threads (PARALLEL_SHADING_PIXELS): the
    same composite, bit for bit, as one after the other."""
    from ssnrb.ssnrb_addon import preview

    frame = bunny["frame"]
    args = (frame.gbuffer, frame.inputs, frame.camera, bunny["stand_in"].points, frame.images["lit"], bunny["optics"],
            bunny["world"], bunny["bounds"])
    kwargs = {"lights": frame.lights, "blur_floor": bunny["stand_in"].sigma, "reflection_factor": 2}
    assert bunny["glass"].sum() < preview.PARALLEL_SHADING_PIXELS
    alone = preview.shade_glass(*args, **kwargs)
    monkeypatch.setattr(preview, "PARALLEL_SHADING_PIXELS", 1)
    threaded = preview.shade_glass(*args, **kwargs)
    assert alone["reflection"].any() and alone["refraction"].any()
    for name in ("glass", "refraction", "reflection"):
        assert np.array_equal(threaded[name], alone[name]), name


def test_with_the_comparison_eevee_s_own_refraction_fills_where_the_prior_fails(bunny):
    from ssnrb.ssnrb_addon.preview import shade_composite

    frame, glass, valid = bunny["frame"], bunny["glass"], bunny["valid"]
    composite, shaded = shade_composite(frame, bunny["points"], valid, bunny["optics"], bunny["world"],
                                        bunny["bounds"], compare=True, stand_in=bunny["stand_in"])
    failed = glass & ~valid
    own = frame.images["eevee"] * shaded["surface"].absorbed
    assert np.allclose(composite[failed], own[failed], atol=1e-6)
    assert np.array_equal(composite[~glass], frame.images["eevee"][~glass])
    assert np.array_equal(shaded["glass"][~glass], np.zeros_like(composite[~glass]))


def test_the_lights_the_glass_shows_bring_it_nearer_cycles(bunny):
    """Where the glass's refracted or mirrored ray meets the template's area light first, the preview shows the
    light at the radiance Cycles gives it (neither EEVEE image draws a light as a surface); those pixels come nearer
    the Cycles reference than the lit image's lookup there. Measured at 64 px: 6 pixels, display L1 0.045 with the
    light, 0.375 without."""
    from dataclasses import replace

    from ssnrb.ssnrb_addon.preview import shade_composite

    frame = bunny["frame"]
    assert [emitter.shape for emitter in frame.lights] == ["rectangle"]
    args = (bunny["points"], bunny["valid"], bunny["optics"], bunny["world"], bunny["bounds"])
    with_lights, _ = shade_composite(frame, *args, compare=True)
    without, _ = shade_composite(replace(frame, lights=()), *args, compare=True)
    changed = np.abs(with_lights - without).max(-1) > 1e-3
    reference = bunny["reference"]
    lit_l1, unlit_l1 = _display_l1(with_lights, reference, changed), _display_l1(without, reference, changed)
    print(f"{int(changed.sum())} pixels show the light: display L1 {lit_l1:.4f} with it, {unlit_l1:.4f} without")
    assert changed.sum() >= 3 and lit_l1 < 0.5 * unlit_l1


def test_the_lit_image_has_cycles_light_outside_the_glass(bunny):
    """The lit glass-free image (what the preview refracts, and shows around the glass without the comparison) is
    rendered at the preview's samples with EEVEE's ray tracing, so the light the red and green walls bounce is in
    it as in Cycles. Measured at 64 px, 4 samples, display L1 to Cycles outside the glass: 0.0360; the lit image as it
    was (held at one sample by the data layers' override, no ray tracing) 0.0776."""
    from ssnrb.ssnrb_addon.preview import render_preview_frame

    frame = render_preview_frame(bunny["scene"], bunny["roles"], bunny["bounds"], bunny["size"], 4, False)
    outside = ~bunny["glass"]
    error = _display_l1(frame.images["lit"], bunny["reference"], outside)
    print(f"lit image outside the glass: display L1 {error:.4f} to Cycles")
    assert error < 0.055


def test_a_lit_image_at_twice_the_size_is_read_at_the_same_points(bunny):
    """The refraction read from a lookup image at 2x the G-buffer's size (the preview's supersampled lit image)
    lands where the same read of the 1x image lands: on an image that is linear in the pixel's NDC, which a
    bilinear read and a symmetric blur reproduce exactly, the two refractions agree inside the screen. A read that
    kept the 1x texel coordinates would be off by a whole image's worth of the ramp."""
    from ssnrb.ssnrb_addon.numpy_rbuffer import project_to_ndc
    from ssnrb.ssnrb_addon.preview import shade_glass

    frame, glass = bunny["frame"], bunny["glass"]
    height, width = glass.shape

    def ramp(h, w):  # (h, w, 3): the NDC of each pixel centre, and a constant
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        return np.stack([(2 * x + 1) / w - 1, 1 - (2 * y + 1) / h, np.full((h, w), 0.5, np.float32)], -1) + 1.5

    args = (frame.gbuffer, frame.inputs, frame.camera, bunny["points"])
    rest = (bunny["optics"], bunny["world"], bunny["bounds"])
    coarse = shade_glass(*args, ramp(height, width), *rest)["refraction"]
    fine = shade_glass(*args, ramp(height, width), *rest, lookup_image=ramp(2 * height, 2 * width))["refraction"]
    ndc, _ = project_to_ndc(bunny["points"], frame.inputs["V"], frame.inputs["P"])
    inside = glass & (np.abs(ndc).max(axis=0) < 0.8)
    assert inside.sum() > 100
    assert np.abs(fine[inside] - coarse[inside]).max() < 1e-4
    assert np.abs(coarse[inside][:, 0] - 1.5 - ndc[0][inside]).max() < 1e-4  # both read the points' own NDC


def test_the_lit_image_s_preview_pixel_is_the_mean_of_its_supersamples():
    """render.box_downsampled against scikit-image's block mean."""
    from skimage.transform import downscale_local_mean

    from ssnrb.ssnrb_addon.render import box_downsampled

    image = np.random.default_rng(0).random((12, 18, 3), dtype=np.float32)
    assert np.allclose(box_downsampled(image, 2), downscale_local_mean(image, (2, 2, 1)), atol=1e-6)
    assert box_downsampled(image, 1) is image


def test_from_eight_samples_the_lit_image_is_rendered_at_2x2_pixels(bunny):
    """render.lit_supersampling: at 8 samples the lit image is rendered at twice the preview's width and height
    with 4 TAA samples, the image shown is its block means (the shading's read of it: the ramp test above); with
    only rough glass it stays at 1x."""
    from dataclasses import replace

    from ssnrb.ssnrb_addon.preview import render_preview_frame
    from ssnrb.ssnrb_addon.render import box_downsampled, lit_supersampling

    height, width = bunny["glass"].shape
    assert lit_supersampling(7, width * height) == 1 and lit_supersampling(8, 512 * 288) == 1
    assert lit_supersampling(16, width * height, smooth_glass=False) == 1  # frosted: a rough pane only
    frame = render_preview_frame(bunny["scene"], bunny["roles"], bunny["bounds"], bunny["size"], 8, False)
    assert frame.images["lookup"].shape == (2 * height, 2 * width, 3)
    assert np.array_equal(frame.images["lit"], box_downsampled(frame.images["lookup"], 2))
    assert bunny["frame"].images["lookup"] is None  # the fixture's one sample
    rough = replace(bunny["roles"], glass=[replace(g, roughness=0.3) for g in bunny["roles"].glass])
    frame = render_preview_frame(bunny["scene"], rough, bunny["bounds"], bunny["size"], 8, False)
    assert frame.images["lookup"] is None and frame.images["lit"].shape == (height, width, 3)
