"""The preview's glass shading (ssnrb_addon/glass_shading.py) against closed forms and per-pixel loops."""

import numpy as np
import pytest

from ssnrb.ssnrb_addon import glass_shading as gs
from probe_room import equirect_directions, room_exit


def test_fresnel_at_normal_incidence_grazing_and_total_internal_reflection():
    for ior in (1.33, 1.5, 2.42):
        assert gs.fresnel_dielectric(1.0, ior) == pytest.approx(((ior - 1) / (ior + 1)) ** 2, rel=1e-5)
        assert gs.fresnel_dielectric(0.0, ior) == pytest.approx(1.0, abs=1e-6)
    # from inside glass (eta = 1 / IOR) beyond the critical angle: everything reflects
    critical = np.sqrt(1.0 - (1 / 1.5) ** 2)  # cos of asin(1 / 1.5)
    assert gs.fresnel_dielectric(critical * 0.9, 1 / 1.5) == 1.0
    assert gs.fresnel_dielectric(critical * 1.1, 1 / 1.5) < 1.0


def test_fresnel_equals_the_s_and_p_reflectances_of_snell():
    """Against Fresnel's equations written with angles (sin / tan forms), not with cosines as the code is."""
    ior = 1.5
    theta = np.linspace(0.05, 1.5, 40)
    theta_t = np.arcsin(np.sin(theta) / ior)
    r_s = (np.sin(theta - theta_t) / np.sin(theta + theta_t)) ** 2
    r_p = (np.tan(theta - theta_t) / np.tan(theta + theta_t)) ** 2
    np.testing.assert_allclose(gs.fresnel_dielectric(np.cos(theta), ior), 0.5 * (r_s + r_p), rtol=1e-4, atol=1e-6)


def test_beer_lambert_through_a_slab_is_the_exact_exponential():
    sigma = np.array([2.7, 0.6, 2.4])
    thickness = np.array([0.0, 0.25, 1.0])
    expected = np.exp(-sigma[None] * thickness[:, None])
    np.testing.assert_allclose(gs.beer_lambert(sigma, thickness), expected, rtol=1e-6)


def _kernel_1d(level: int) -> np.ndarray:
    """The 1-D footprint of pyramid level ``level`` built independently: the dilated B3 kernels convolved."""
    kernel = np.array([1.0])
    for k in range(level + 1):
        dilated = np.zeros(4 * 2 ** k + 1)
        dilated[:: 2 ** k] = np.array([1, 4, 6, 4, 1]) / 16
        kernel = np.convolve(kernel, dilated)
    return kernel


@pytest.mark.parametrize("full_resolution_levels", [3, 1])  # the preview's; and every wide level kept sparser
def test_each_blur_level_is_its_footprint_summed_pixel_by_pixel(full_resolution_levels, monkeypatch):
    """Inside the image every level is one kernel (the dilated B3 kernels convolved) summed pixel by pixel, at
    the samples the level keeps and, read between them, within what bilinear reading of a smooth level costs;
    at the border, the first level repeats the border pixel."""
    rng = np.random.default_rng(3)
    height, width = 71, 75
    image = rng.random((height, width, 3)).astype(np.float32)
    monkeypatch.setattr(gs, "FULL_RESOLUTION_LEVELS", full_resolution_levels)
    pyramid = gs.BlurPyramid(image, max_sigma=9.0)
    assert len(pyramid.levels) == 5  # sigmas 0, 1, 2.24, 4.58, 9.22
    assert pyramid.steps == ([1, 1, 1, 1, 2] if full_resolution_levels == 3 else [1, 1, 2, 4, 8])

    def summed(kernel, row, col):
        radius = len(kernel) // 2
        expected = np.zeros(3)
        for dy, wy in zip(range(-radius, radius + 1), kernel):
            for dx, wx in zip(range(-radius, radius + 1), kernel):
                y, x = np.clip(row + dy, 0, height - 1), np.clip(col + dx, 0, width - 1)
                expected += wy * wx * image[y, x]
        return expected

    for level in range(1, len(pyramid.levels)):
        kernel = _kernel_1d(level - 1)
        radius, step = len(kernel) // 2, pyramid.steps[level]
        offsets = np.arange(-radius, radius + 1)
        assert np.sqrt((kernel * offsets ** 2).sum()) == pytest.approx(pyramid.sigmas[level], rel=1e-6)
        first, last = -(-radius // step) * step, (width - 1 - radius) // step * step
        inside = [(row, col) for row, col in ((36 // step * step, 38 // step * step), (first, last))  # off the border
                  if radius <= min(row, col) and row <= height - 1 - radius and col <= width - 1 - radius]
        assert len(inside) == 2
        for row, col in inside + ([(0, 0), (height - 1, 3), (7, width - 1)] if level == 1 else []):
            read = pyramid.level_read(level, np.array([col]), np.array([row]))[0]
            np.testing.assert_allclose(read, summed(kernel, row, col), rtol=1e-4, atol=1e-5)
        if step > 1 and inside:  # between kept samples: bilinear in a level whose kernel is wider than its step
            row, col = inside[0][0] + step // 2, inside[0][1] + step // 2 - 1
            read = pyramid.level_read(level, np.array([col]), np.array([row]))[0]
            np.testing.assert_allclose(read, summed(kernel, row, col), atol=0.02)


def test_a_read_between_levels_mixes_them_linearly_in_sigma():
    rng = np.random.default_rng(4)
    image = rng.random((16, 16, 3)).astype(np.float32)
    pyramid = gs.BlurPyramid(image, max_sigma=3.0)
    x, y = np.array([4.25, 7.0]), np.array([9.5, 3.0])
    s1, s2 = pyramid.sigmas[1], pyramid.sigmas[2]
    sigma = np.array([s1, 0.25 * s1 + 0.75 * s2])
    read = pyramid.read(x, y, sigma)
    np.testing.assert_allclose(read[0], pyramid.level_read(1, x[:1], y[:1])[0], rtol=1e-5)
    expected = 0.25 * pyramid.level_read(1, x[1:], y[1:]) + 0.75 * pyramid.level_read(2, x[1:], y[1:])
    np.testing.assert_allclose(read[1], expected[0], rtol=1e-5)
    np.testing.assert_allclose(pyramid.read(x, y, np.zeros(2)), gs.bilinear(image, x, y), rtol=1e-6)


def test_blur_width_grows_with_roughness_and_distance_and_shrinks_with_depth():
    projection = np.array([[2.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, -1.0, -0.2], [0, 0, -1.0, 0]])
    sigma = gs.blur_sigma_pixels(np.array([0.0, 0.3, 0.6, 0.3]), np.array([1.0, 1.0, 1.0, 2.0]),
                                 np.array([5.0, 5.0, 5.0, 5.0]), 100, projection, spread_per_alpha=1.0,
                                 pixel_sigma=0.0)
    # one pixel at depth 5 is 2 * 5 / (100 * 2) = 0.05 world units; alpha = 0.09 over 1 unit -> 1.8 px
    np.testing.assert_allclose(sigma, [0.0, 1.8, 7.2, 3.6], rtol=1e-5)
    # a pixel's own footprint adds in quadrature: smooth glass keeps it, rough glass barely changes
    with_pixel = gs.blur_sigma_pixels(np.array([0.0, 0.6]), np.array([1.0, 1.0]), np.array([5.0, 5.0]), 100,
                                      projection, spread_per_alpha=1.0, pixel_sigma=0.5)
    np.testing.assert_allclose(with_pixel, [0.5, np.hypot(7.2, 0.5)], rtol=1e-5)


def _flat_glass_frame(height=4, width=5, ior=1.5, thickness=0.5, tilt=0.0):
    """A pane facing the camera at the origin looking down -z: front at z = -2, back ``thickness`` behind."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    frame = {"opaque.coverage": np.zeros((height, width), np.float32)}
    normal = np.array([np.sin(tilt), 0.0, np.cos(tilt)], np.float32)
    for name, z in (("front", -2.0), ("back", -2.0 - thickness)):
        position = np.stack([xs * 0.01, ys * 0.01, np.full_like(xs, z)], -1)
        for i, axis in enumerate("xyz"):
            frame[f"glass0.{name}.position.{axis}"] = position[..., i]
            frame[f"glass0.{name}.normal.{axis}"] = np.full_like(xs, normal[i] * (1 if name == "front" else -1))
    frame["glass0.coverage"] = np.ones((height, width), np.float32)
    frame["glass0.ior"] = np.full((height, width), ior, np.float32)
    return frame


def test_the_composite_mixes_reflection_and_absorbed_refraction_by_fresnel():
    optics = [gs.GlassOptics(ior=1.5, colour=(0.9, 1.0, 1.0), absorption=(2.0, 0.5, 0.0))]
    surface = gs.glass_surface(_flat_glass_frame(thickness=0.5), (0.0, 0.0, 0.0), optics)
    assert surface.mask.all()
    f = surface.fresnel[0, 0]
    assert f == pytest.approx(0.04, abs=2e-3)  # near-normal view of IOR 1.5
    t = np.array([0.81, 1.0, 1.0]) * np.exp(-np.array([2.0, 0.5, 0.0]) * 0.5)
    np.testing.assert_allclose(surface.transmittance[0, 0], t, rtol=2e-3)
    refraction = np.full((4, 5, 3), 0.5, np.float32)
    reflection = np.full((4, 5, 3), 2.0, np.float32)
    shaded = gs.composite_glass(surface, refraction, reflection)
    np.testing.assert_allclose(shaded[0, 0], f * 2.0 + (1 - f) * t * 0.5, rtol=1e-5)
    # with the back interface's loss: the refracted ray meets the parallel back at normal incidence too
    f_back = surface.back_fresnel[0, 0]
    assert f_back == pytest.approx(f, rel=0.05)
    np.testing.assert_allclose(gs.composite_glass(surface, refraction, reflection, back_fresnel=True)[0, 0],
                               f * 2.0 + (1 - f) * (1 - f_back) * t * 0.5, rtol=1e-5)
    # the broken variants differ, each by the term it drops
    assert not np.allclose(gs.composite_glass(surface, refraction, reflection, fresnel=False), shaded)
    assert not np.allclose(gs.composite_glass(surface, refraction, reflection, transmittance=False), shaded)


def test_the_surface_is_held_on_the_glass_pixels_and_its_images_fill_the_rest():
    """GlassSurface keeps each field on the glass pixels (``at``), in the order of the frame's glass pixels, and
    makes a field's frame-sized image on first use, the no-glass value elsewhere (ior 1, transmittance 1)."""
    frame = _flat_glass_frame(height=6, width=7)
    frame["glass0.coverage"][::2, 1:4] = 0.0
    optics = [gs.GlassOptics(ior=1.5, colour=(0.9, 1.0, 1.0), absorption=(2.0, 0.5, 0.0))]
    surface = gs.glass_surface(frame, (0.0, 0.0, 0.0), optics)
    covered = frame["glass0.coverage"] > 0.5
    assert np.array_equal(surface.mask, covered) and np.array_equal(surface.pixels, np.flatnonzero(covered))
    for name, fill in (("ior", 1.0), ("transmittance", 1.0), ("exit", 0.0), ("fresnel", 0.0)):
        image = surface.image(name)
        assert image is getattr(surface, name)  # made once
        assert np.array_equal(image[covered], surface.at(name))
        assert np.all(image[~covered] == fill)
    assert surface.at("ior").shape == (covered.sum(),) and surface.at("exit").shape == (covered.sum(), 3)
    assert np.allclose(surface.at("ior"), 1.5)
    mirrored = gs.reflected_directions(surface, on_glass=True)  # from the held values
    assert np.array_equal(mirrored, gs.reflected_directions(surface)[covered])
    with pytest.raises(AttributeError):
        surface.colour


def test_a_grazing_view_reflects_more_and_mirrors_about_the_normal():
    frame = _flat_glass_frame(tilt=1.3)  # the pane turned 74 degrees away from the camera
    surface = gs.glass_surface(frame, (0.0, 0.0, 0.0), [gs.GlassOptics(ior=1.5)])
    cosine = abs(np.sum(surface.view[0, 0] * surface.normal[0, 0]))
    assert surface.fresnel[0, 0] == pytest.approx(gs.fresnel_dielectric(cosine, 1.5), rel=1e-6)
    assert surface.fresnel[0, 0] > 0.2
    mirrored = gs.reflected_directions(surface)[0, 0]
    v, n = surface.view[0, 0], surface.normal[0, 0]
    np.testing.assert_allclose(np.dot(mirrored, n), -np.dot(v, n), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(mirrored), 1.0, rtol=1e-6)


def test_a_ray_through_a_parallel_pane_leaves_in_its_own_direction():
    """Two refractions through parallel faces give back the incoming direction (and a tilted pane too)."""
    for tilt in (0.0, 0.6):
        surface = gs.glass_surface(_flat_glass_frame(tilt=tilt), (0.3, -0.2, 0.0), [gs.GlassOptics(ior=1.5)])
        leaving = gs.exit_directions(surface, surface.back_normal)
        np.testing.assert_allclose(leaving, surface.view, atol=1e-5)


def test_the_world_map_reads_blenders_equirectangular_convention():
    """Longitude pi - 2 pi u (u from the left), latitude pi / 2 - pi v (v from the top), wrapping in longitude."""
    height, width = 8, 16
    rows, cols = np.mgrid[0:height, 0:width]
    longitude = np.pi - 2 * np.pi * (cols + 0.5) / width
    latitude = np.pi / 2 - np.pi * (rows + 0.5) / height
    directions = np.stack([np.cos(latitude) * np.cos(longitude), np.cos(latitude) * np.sin(longitude),
                           np.sin(latitude)], -1)
    image = np.random.default_rng(5).random((height, width, 3)).astype(np.float32)
    np.testing.assert_allclose(gs.WorldMap(image)(directions), image, atol=1e-5)
    # halfway across the seam (longitude pi): the mean of the first and last columns
    seam = np.array([np.cos(latitude[3, 0]) * -1.0, 0.0, np.sin(latitude[3, 0])])
    np.testing.assert_allclose(gs.WorldMap(image)(seam[None])[0], 0.5 * (image[3, 0] + image[3, -1]), atol=1e-5)
    np.testing.assert_allclose(gs.WorldMap(colour=(0.2, 0.3, 0.4))(directions[:2, :2]), np.full((2, 2, 3), [0.2, 0.3, 0.4]),
                               rtol=1e-6)


def test_the_scene_probe_follows_a_ray_from_off_its_centre_to_the_surface_it_meets():
    """A room (the cube of side 4, its top open to a blue world) as a probe sees it from an off-centre point: each
    texel's colour codes its surface point (0.5 + p / 8). Rays from elsewhere in the room, marched against the
    probe's distances (SceneProbe.along), read the colour of the point they meet: well within a texel's width,
    where a lookup by direction alone (a world map of the same image) is off by the ray's offset from the centre;
    rays out through the open top see the world."""
    height, width = 256, 512
    centre = np.array([0.5, 0.2, -0.3])
    towards = equirect_directions(height, width)
    points, top = room_exit(np.broadcast_to(centre, towards.shape), towards)
    distance = np.where(top, np.inf, np.linalg.norm(points - centre, axis=-1))
    sky = (0.1, 0.2, 0.9)
    image = np.where(top[..., None], sky, 0.5 + points / 8)
    probe = gs.SceneProbe(image, distance, centre, gs.WorldMap(colour=sky))

    rng = np.random.default_rng(11)
    origins = (centre + rng.uniform(-0.9, 0.9, (4000, 3))).astype(np.float32)
    directions = rng.normal(size=(4000, 3)).astype(np.float32)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    met, out_of_top = room_exit(origins.astype(np.float64), directions.astype(np.float64))
    seen = probe.along(origins, directions)
    by_direction = gs.WorldMap(image.astype(np.float32))(directions)
    walls = ~out_of_top
    error = np.linalg.norm((seen[walls] - 0.5) * 8 - met[walls], axis=-1)
    naive = np.linalg.norm((by_direction[walls] - 0.5) * 8 - met[walls], axis=-1)
    print(f"point met: median error {np.median(error):.4f} (95th percentile {np.percentile(error, 95):.4f}), "
          f"by direction alone {np.median(naive):.4f}; texel width at the walls about {2 * np.pi * 2 / width:.4f}")
    assert np.median(error) < 0.01 and np.percentile(error, 95) < 0.05
    assert np.median(naive) > 0.3
    # out through the top: the world, but for rays that then pass over a wall's top edge, which seen from the centre
    # they pass behind (the probe cannot tell over a wall from into it)
    sky_share = np.mean(np.all(np.abs(seen[out_of_top] - sky) < 1e-6, axis=-1))
    print(f"rays out of the top that see the world: {sky_share:.3f}")
    assert out_of_top.sum() > 300 and sky_share > 0.85
    # sliced on two threads, the same answers as one slice
    np.testing.assert_array_equal(np.concatenate([probe.along(origins[:1000], directions[:1000]),
                                                  probe.along(origins[1000:], directions[1000:])]), seen)


def _flat_glass(covered: np.ndarray) -> np.ndarray:
    """B's glass inputs (1, Cg, H, W) of one flat glass object covering ``covered``: its guide is flat inside."""
    from ssnrb.formats.frames import GLASS_INPUT_LAYOUT, layout_slice

    channels = sum(size for _, size in GLASS_INPUT_LAYOUT)
    glass = np.zeros((1, channels) + covered.shape, np.float32)
    glass[0, layout_slice(GLASS_INPUT_LAYOUT, "coverage")] = covered
    glass[0, layout_slice(GLASS_INPUT_LAYOUT, "front.normal").start + 2] = covered
    return glass


def test_the_reflection_traced_on_every_kth_pixel_is_upsampled_and_thin_glass_is_traced_itself():
    """shade_glass's reflection at a lower internal resolution (upsampled_reflection), against the reflection
    traced at every pixel, where the reflection is linear across the glass (reproduced exactly but at the glass's
    rim cells) and where the glass is thinner than the factor (each of its pixels traced itself)."""
    height, width, factor = 40, 48, 4
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float32)
    # colour and the hit's distance, as shade_glass traces them
    colour = np.stack([rows / height, cols / width, 0.25 + 0.5 * rows / height, 3.0 + cols / width], axis=-1)
    covered = np.zeros((height, width), bool)
    covered[5:35, 6:40] = True     # a pane
    covered[2:38, 44] = True       # a rod one pixel wide, between the samples' columns (every 4th from 2)
    traced = []

    def reflected_at(pixels):
        traced.append(int(pixels.sum()))
        return colour[pixels]

    result = gs.upsampled_reflection(reflected_at, covered, _flat_glass(covered), factor)
    assert traced[0] == covered[2::4, 2::4].sum()  # the samples first
    rod = covered.copy()
    rod[:, :44] = False
    assert traced[1:] == [rod.sum()] and np.array_equal(result[rod], colour[rod])  # the rod: no sample near it
    inner = np.zeros_like(covered)
    inner[6:31, 6:38] = True  # pixels whose bilinear neighbours are all samples inside the pane
    assert np.abs(result[inner] - colour[inner]).max() < 1e-5
    assert np.abs(result[covered] - colour[covered]).max() < 0.06  # the rim: the nearest samples, a cell off at most
    assert not result[~covered].any()
    assert traced[0] + sum(traced[1:]) < covered.sum() / 8  # a sixteenth of the pane's rays, plus the rod's
    only_rod = gs.upsampled_reflection(reflected_at, rod, _flat_glass(rod), factor)  # no sample on the glass at all
    assert traced[-1] == rod.sum() and np.array_equal(only_rod[rod], colour[rod]) and not only_rod[~rod].any()
