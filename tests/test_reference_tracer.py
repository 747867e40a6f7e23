"""The reference refraction tracer against closed-form optics (and the camera helpers)."""

import numpy as np
import pytest
import trimesh

import reference_tracer as rt
from ssnrb.formats.camera import camera_ray_directions, ndc_to_pixel, project_points


def _ground(z=0.0, size=40.0):
    """Opaque slab whose top face is the plane z = ``z``."""
    ground = trimesh.creation.box(extents=(size, size, 0.1))
    ground.apply_translation((0.0, 0.0, z - 0.05))
    return ground


def _orbit_camera(target, distance, polar_deg, azimuth_deg, size=64, fov_deg=50.0):
    theta, phi = np.radians(polar_deg), np.radians(azimuth_deg)
    target = np.asarray(target, dtype=float)
    location = target + distance * np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                             np.cos(theta)])
    up = (0.0, 1.0, 0.0) if polar_deg == 0 else (0.0, 0.0, 1.0)
    view, projection = rt.camera_matrices(location, target, up, np.radians(fov_deg), 1.0, 0.1, 100.0)
    return camera_ray_directions(view, projection, size, size)


def _radial_normals(mesh, centre, sign=1.0):
    offset = np.asarray(mesh.vertices) - np.asarray(centre, dtype=float)
    return sign * offset / np.linalg.norm(offset, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- helpers


def test_refract_obeys_snell_and_flags_tir():
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(200, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where((np.sum(d * normal, axis=1) > 0)[:, None], -d, d)  # towards the surface
    for eta in (1 / 1.5, 1.5, 1 / 1.33, 1.33):
        out = rt.refract(d, normal, eta)
        sin_i = np.linalg.norm(np.cross(d, normal), axis=1)
        tir = eta * sin_i > 1.0
        assert np.array_equal(np.isnan(out).any(axis=1), tir)
        ok = ~tir
        sin_t = np.linalg.norm(np.cross(out[ok], normal[ok]), axis=1)
        np.testing.assert_allclose(sin_t, eta * sin_i[ok], atol=1e-12)  # n1 sin(i) = n2 sin(t)
        np.testing.assert_allclose(np.linalg.norm(out[ok], axis=1), 1.0, atol=1e-12)
        assert np.all(np.sum(out[ok] * normal[ok], axis=1) < 0)  # transmitted to the far side
        # coplanar with the incident ray and the normal
        np.testing.assert_allclose(np.sum(np.cross(d[ok], normal[ok]) * out[ok], axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(rt.refract(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0]), 1 / 1.5),
                               [0.0, 0.0, -1.0], atol=1e-15)


def test_slab_exit_offset_closed_form():
    assert rt.slab_exit_offset(0.0, 2.0, 1.5) == pytest.approx(0.0)
    assert rt.slab_exit_offset(0.3, 2.0, 1.0) == pytest.approx(0.0, abs=1e-15)
    theta, t, n = np.radians(30.0), 0.5, 1.5
    theta_r = np.arcsin(np.sin(theta) / n)
    # along the slab the ray moves t*tan(theta_r) instead of t*tan(theta): project perpendicular
    expected = t * (np.tan(theta) - np.tan(theta_r)) * np.cos(theta)
    assert rt.slab_exit_offset(theta, t, n) == pytest.approx(expected, rel=1e-12)


def test_camera_matrices_central_ray_points_at_look_at():
    location, look_at = np.array([3.0, -4.0, 2.5]), np.array([0.5, 0.25, 0.75])
    height, width = 33, 65  # odd: one pixel centre sits exactly on the optical axis
    fov = np.radians(40.0)
    view, projection = rt.camera_matrices(location, look_at, (0, 0, 1), fov, width / height, 0.1, 50.0)
    origin, directions = camera_ray_directions(view, projection, height, width)
    np.testing.assert_allclose(origin, location, atol=1e-12)
    forward = (look_at - location) / np.linalg.norm(look_at - location)
    np.testing.assert_allclose(directions[height // 2, width // 2], forward, atol=1e-12)
    # OpenGL conventions: look_at on -Z of view space, rotation orthonormal, NDC centre
    np.testing.assert_allclose(view[:3, :3] @ view[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose((view @ np.append(look_at, 1.0))[:3],
                               [0, 0, -np.linalg.norm(look_at - location)], atol=1e-12)
    ndc, w = project_points(view, projection, look_at)
    np.testing.assert_allclose(ndc, [0.0, 0.0], atol=1e-12)
    assert w > 0
    # rays go back to their pixel centres; image up is world up-ish, right is right
    row, column = ndc_to_pixel(project_points(view, projection, origin + 3.0 * directions)[0], height, width)
    np.testing.assert_allclose(row, np.arange(height)[:, None] + 0.5 + 0 * column, atol=1e-9)
    np.testing.assert_allclose(column, np.arange(width)[None, :] + 0.5 + 0 * row, atol=1e-9)
    right = np.cross(forward, [0, 0, 1])
    assert directions[height // 2, -1] @ right > directions[height // 2, 0] @ right
    assert directions[0, width // 2, 2] > directions[-1, width // 2, 2]
    # the vertical field of view: top-centre pixel centre at NDC y = 1 - 1/H
    angle = np.arccos(directions[0, width // 2] @ forward)
    assert angle == pytest.approx(np.arctan(np.tan(fov / 2) * (1 - 1 / height)), abs=1e-12)
    # near and far planes go to NDC z = -1 and +1
    for depth, z in ((0.1, -1.0), (50.0, 1.0)):
        clip = projection @ np.array([0.0, 0.0, -depth, 1.0])
        assert clip[2] / clip[3] == pytest.approx(z, abs=1e-12)


# ----------------------------------------------------------------------------- (a) slab


def _slab_analytic(origin, directions, ior, lo, hi):
    """Closed form for a ray grid over a glass slab (box [lo, hi]) above the ground z = 0.

    Returns (expected positions, mask of rays with a closed-form answer, entered flags).
    Rays that enter or leave through a side face (or graze an edge) get mask False.
    """
    d = directions.reshape(-1, 3)
    o = np.broadcast_to(origin, d.shape)
    z0, z1 = lo[2], hi[2]
    margin = 1e-4
    expected = np.full(d.shape, np.nan)
    known = np.zeros(len(d), dtype=bool)
    entered = np.zeros(len(d), dtype=bool)
    down = d[:, 2] < -1e-6
    # ray/box overlap (slab method) to find rays that miss the glass entirely
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a, t_b = (lo - o) / d, (hi - o) / d
    near = np.nanmax(np.minimum(t_a, t_b), axis=1)
    far = np.nanmin(np.maximum(t_a, t_b), axis=1)
    misses = (far < near - margin) | (far < 0)
    # straight to the ground
    t_ground = -o[:, 2] / d[:, 2]
    straight = o + t_ground[:, None] * d
    use = down & misses
    expected[use], known[use] = straight[use], True
    # through the top face: Snell on the tangential components, then the bottom face
    t1 = (z1 - o[:, 2]) / d[:, 2]
    p1 = o + t1[:, None] * d
    inside_top = np.all((p1[:, :2] > lo[:2] + margin) & (p1[:, :2] < hi[:2] - margin), axis=1)
    tangential = d[:, :2] / ior
    inner = np.concatenate([tangential, -np.sqrt(1.0 - np.sum(tangential ** 2, axis=1))[:, None]], axis=1)
    p2 = p1 + ((z0 - z1) / inner[:, 2])[:, None] * inner
    inside_bottom = np.all((p2[:, :2] > lo[:2] + margin) & (p2[:, :2] < hi[:2] - margin), axis=1)
    # leaving: tangential components multiply back by ior -> the incident direction
    p3 = p2 + (-z0 / d[:, 2])[:, None] * d
    use = down & inside_top & inside_bottom & (o[:, 2] > z1)
    expected[use], known[use], entered[use] = p3[use], True, True
    shape = directions.shape[:-1]
    return expected.reshape(shape + (3,)), known.reshape(shape), entered.reshape(shape)


@pytest.mark.parametrize("ior", [1.5, 1.33])
@pytest.mark.parametrize("polar_deg, azimuth_deg", [(0, 0), (25, 30), (45, -60)])
def test_slab_matches_closed_form(ior, polar_deg, azimuth_deg):
    lo, hi = np.array([-1.5, -1.2, 0.8]), np.array([1.5, 1.2, 1.2])
    slab = trimesh.creation.box(bounds=np.stack([lo, hi]))
    origin, directions = _orbit_camera((0.0, 0.0, 0.5), 5.0, polar_deg, azimuth_deg)
    result = rt.trace_refraction(origin, directions, [(slab, ior)], [_ground()])
    expected, known, entered = _slab_analytic(origin, directions, ior, lo, hi)
    assert entered.sum() > 500 and (known & ~entered).sum() > 100
    assert np.all(result["valid"][known])
    assert np.all(result["hit_opaque_index"][known] == 0)
    np.testing.assert_array_equal(result["interfaces"][known], np.where(entered[known], 2, 0))
    np.testing.assert_allclose(result["position"][known], expected[known], atol=1e-6, rtol=0)
    assert np.max(np.abs(result["position"][known] - expected[known])) < 1e-9
    # the shift from the unrefracted line is the textbook slab displacement
    d = directions[entered] / np.linalg.norm(directions[entered], axis=1, keepdims=True)
    shift = np.linalg.norm(np.cross(result["position"][entered] - origin, d), axis=1)
    theta = np.arccos(-d[:, 2])
    np.testing.assert_allclose(shift, rt.slab_exit_offset(theta, hi[2] - lo[2], ior), atol=1e-9)
    # and the exit direction is the incident one
    np.testing.assert_allclose(result["direction"][entered], d, atol=1e-12)


# ----------------------------------------------------------------------------- (b) sphere


def test_ray_through_sphere_centre_passes_straight():
    centre = np.array([0.2, -0.1, 1.5])
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    sphere.apply_translation(centre)
    ground = _ground()
    rng = np.random.default_rng(1)
    towards = rng.normal(size=(12, 3))
    towards[:, 2] = np.abs(towards[:, 2]) + 0.5  # cameras above, looking down through the centre
    towards = np.concatenate([towards, sphere.vertices[:3] - centre + [0, 0, 1.2]])  # some through vertices
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    origins = centre + 4.0 * towards
    directions = -towards
    straight = origins + (-origins[:, 2] / directions[:, 2])[:, None] * directions

    exact = rt.Scene([(sphere, 1.5, True, _radial_normals(sphere, centre))], [ground])
    out = rt.trace_rays(exact, origins, directions)
    assert np.all(out["valid"]) and np.all(out["interfaces"] == 2)
    np.testing.assert_allclose(out["position"], straight, atol=1e-9)

    # trimesh's own (angle-weighted, like Blender's) vertex normals are a hair off radial
    approx = rt.trace_rays(rt.Scene([(sphere, 1.5, True)], [ground]), origins, directions)
    assert np.all(approx["valid"])
    assert np.max(np.linalg.norm(approx["position"] - straight, axis=1)) < 0.05


def test_smooth_sphere_image_lands_on_the_ground():
    """(Its speed is bench/tracer_speed.py's: ``ssnrb bench tracer``.)"""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    sphere.apply_translation((0.0, 0.0, 1.5))
    origin, directions = _orbit_camera((0.0, 0.0, 1.0), 5.0, 30, 20)
    scene = rt.Scene([(sphere, 1.5, True)], [_ground()])
    result = rt.trace_refraction(origin, directions, None, None, scene=scene)
    valid = result["valid"]
    assert valid.mean() > 0.9 and np.any(result["interfaces"][valid] == 2)
    np.testing.assert_allclose(result["position"][valid][:, 2], 0.0, atol=1e-9)
    assert np.all(np.isnan(result["position"][~valid]))
    assert np.all(result["hit_opaque_index"][~valid] == -1)


# ----------------------------------------------------------------------------- (c) TIR


def _right_prism():
    """Right-angle prism: legs on z = 1 (bottom) and x = 0, hypotenuse x + (z - 1) = 1."""
    corners = np.array([[0, 0], [1, 0], [0, 1]], dtype=float)
    points = [(x, y, 1.0 + z) for x, z in corners for y in (-1.0, 1.0)]
    return trimesh.Trimesh(vertices=np.array(points)).convex_hull


def test_total_internal_reflection_mirrors_and_beyond_the_limit_ends_the_path():
    prism = _right_prism()
    assert prism.is_winding_consistent and prism.volume > 0
    ceiling = _ground(z=5.1)  # the opaque slab spans z in [5, 5.1]: its bottom face is z = 5
    wall = trimesh.creation.box(extents=(0.1, 4.0, 10.0))
    wall.apply_translation((-2.05, 0.0, 0.0))  # its face towards the prism is x = -2
    origin, direction = np.array([[0.3, 0.1, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    # inside, the ray meets the hypotenuse at 45 degrees; critical angle asin(1/1.5) = 41.8: with no
    # reflection allowed the path ends there
    scene = rt.Scene([(prism, 1.5)], [ceiling, wall])
    tir = rt.trace_rays(scene, origin, direction, tir_reflections=0)
    assert not tir["valid"][0] and tir["reason"][0] == rt.REASON_TIR
    assert tir["interfaces"][0] == 2 and np.all(np.isnan(tir["position"][0]))
    # mirrored, it turns to -x, leaves the leg x = 0 head-on, undeviated, and meets the wall
    mirrored = rt.trace_rays(scene, origin, direction, tir_reflections=8)
    assert mirrored["valid"][0] and mirrored["reflections"][0] == 1 and mirrored["interfaces"][0] == 2
    np.testing.assert_allclose(mirrored["position"][0], [-2.0, 0.1, 1.7], atol=1e-9)
    assert mirrored["hit_opaque_index"][0] == 1
    # with IOR 1.3 (critical angle 50.3) it leaves the hypotenuse, bent away from the normal
    out = rt.trace_rays(rt.Scene([(prism, 1.3)], [ceiling]), origin, direction)
    assert out["valid"][0] and out["interfaces"][0] == 2
    exit_point = np.array([0.3, 0.1, 1.7])
    normal, tangent = np.array([1.0, 0, 1.0]) / np.sqrt(2), np.array([-1.0, 0, 1.0]) / np.sqrt(2)
    theta_t = np.arcsin(1.3 * np.sin(np.radians(45.0)))
    leaving = np.cos(theta_t) * normal + np.sin(theta_t) * tangent
    expected = exit_point + (5.0 - exit_point[2]) / leaving[2] * leaving
    np.testing.assert_allclose(out["position"][0], expected, atol=1e-9)


# ----------------------------------------------------------------------------- (d) escape


def test_rays_that_miss_every_opaque_object_are_invalid():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    ground = _ground(z=-3.0)
    scene = rt.Scene([(sphere, 1.5, True)], [ground])
    # straight up into the sky: from inside the glass sphere, beside it, through it
    origins = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 1.0], [0.1, 0.2, -2.0]])
    out = rt.trace_rays(scene, origins, np.array([[0.0, 0.0, 1.0]] * 3))
    assert not np.any(out["valid"])
    assert np.all(out["reason"] == rt.REASON_ESCAPED)
    assert list(out["interfaces"]) == [1, 0, 2]
    assert np.all(np.isnan(out["position"])) and np.all(out["hit_opaque_index"] == -1)
    # a whole camera looking away from everything
    view, projection = rt.camera_matrices((0, 0, 3), (0, 0, 10), (0, 1, 0), np.radians(60), 1.0, 0.1, 100)
    origin, directions = camera_ray_directions(view, projection, 16, 16)
    image = rt.trace_refraction(origin, directions, [(sphere, 1.5, True)], [ground])
    assert not image["valid"].any() and np.all(image["interfaces"] == 0)


# ----------------------------------------------------------------------------- (e) nested


def _nested_scene(exact_normals):
    centre = np.zeros(3)
    outer = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    inner.invert()  # the cavity's wall: normals point out of the glass, into the cavity
    shell = trimesh.util.concatenate([outer, inner])
    core = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    glass = [(shell, 1.5, True), (core, 1.8, True)]
    if exact_normals:
        shell_normals = np.concatenate([_radial_normals(outer, centre), _radial_normals(inner, centre, -1.0)])
        glass = [(shell, 1.5, True, shell_normals), (core, 1.8, True, _radial_normals(core, centre))]
    backdrop = trimesh.creation.box(extents=(40, 40, 0.1))
    backdrop.apply_translation((0, 0, -2.05))
    cube = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    cube.apply_translation((1.4, 0.0, -1.0))
    return glass, [backdrop, cube]


def test_nested_sphere_in_hollow_shell():
    glass, opaque = _nested_scene(exact_normals=True)
    scene = rt.Scene(glass, opaque)
    origin, directions = _orbit_camera((0.0, 0.0, 0.0), 4.0, 20, 45, fov_deg=45.0)
    result = rt.trace_refraction(origin, directions, None, None, scene=scene, tir_reflections=0)
    valid = result["valid"]
    assert valid.mean() > 0.5
    assert np.all(np.isfinite(result["position"][valid]))
    counts = set(np.unique(result["interfaces"][valid]))
    # every ray into the shell reaches the cavity (closest approach b/1.5 < 0.7), so 2 is
    # impossible; rays with impact parameter b > 0.7 are totally reflected at the cavity wall
    assert counts == {0, 4, 6}, counts
    tir = result["reason"] == rt.REASON_TIR
    assert tir.sum() > 50 and np.all(result["interfaces"][tir] == 2)
    # mirrored at the cavity wall, those rays come back out of the shell at the angle they went in (a sphere's
    # exit angle is its entry angle, up to the meshes' facets): two interfaces and (nearly always) one
    # reflection, then the backdrop or the world
    mirrored = rt.trace_refraction(origin, directions, None, None, scene=scene, tir_reflections=8)
    assert (mirrored["interfaces"][tir] == 2).all() and (mirrored["reflections"][tir] >= 1).all()
    assert (mirrored["reflections"][tir] == 1).mean() > 0.95
    assert (mirrored["reflections"][~tir] == 0).all()
    assert (mirrored["reason"] == rt.REASON_TIR).sum() < 0.1 * tir.sum()  # a few stay trapped past 8
    assert mirrored["valid"][tir].mean() > 0.5
    assert set(np.unique(result["hit_opaque_index"][valid])) == {0, 1}
    on_backdrop = result["hit_opaque_index"] == 0
    np.testing.assert_allclose(result["position"][on_backdrop][:, 2], -2.0, atol=1e-9)
    # every opaque point is on the surface of what it says it hit
    cube = opaque[1]
    on_cube = result["position"][result["hit_opaque_index"] == 1]
    assert np.all(np.abs(on_cube - cube.centroid).max(axis=1) < 0.3 + 1e-9)
    assert np.allclose(np.abs(on_cube - cube.centroid).max(axis=1), 0.3, atol=1e-9)

    # a ray through the common centre crosses all six interfaces undeviated
    towards = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    ray = rt.trace_rays(scene, 4.0 * towards[None], -towards[None])
    assert ray["valid"][0] and ray["interfaces"][0] == 6
    np.testing.assert_allclose(ray["position"][0], 4.0 * towards - (4.0 * towards[2] + 2.0) / towards[2] * towards,
                               atol=1e-9)

    # the bounce limit cuts exactly the paths with more interfaces
    limited = rt.trace_refraction(origin, directions, None, None, scene=scene, max_interfaces=5)
    deep = valid & (result["interfaces"] == 6)
    assert np.all(limited["reason"][deep] == rt.REASON_BOUNCE_LIMIT) and not limited["valid"][deep].any()
    shallow = valid & (result["interfaces"] <= 4)
    assert np.all(limited["valid"][shallow])
    np.testing.assert_array_equal(limited["position"][shallow], result["position"][shallow])


def test_block_culling_matches_brute_force():
    glass, opaque = _nested_scene(exact_normals=False)
    scene = rt.Scene(glass, opaque)
    origin, directions = _orbit_camera((0.0, 0.0, 0.0), 4.0, 35, 10, size=24, fov_deg=45.0)
    fast = rt.trace_refraction(origin, directions, None, None, scene=scene)
    slow = rt.trace_refraction(origin, directions, None, None, scene=scene, accelerate=False)
    for key in ("valid", "interfaces", "hit_opaque_index", "opaque_face", "reason"):
        np.testing.assert_array_equal(fast[key], slow[key], err_msg=key)
    np.testing.assert_allclose(fast["position"], slow["position"], atol=1e-12, equal_nan=True)


# ----------------------------------------------------------------------------- normals


def test_corner_normals_and_shading_normal_below_the_surface():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    origin, directions = _orbit_camera((0.0, 0.0, 0.0), 4.0, 30, 0, size=16)
    per_vertex = rt.trace_refraction(origin, directions, [(sphere, 1.5, True)], [_ground(-2.0)])
    per_corner = rt.trace_refraction(origin, directions, [(sphere, 1.5, True, sphere.vertex_normals[sphere.faces])],
                                     [_ground(-2.0)])
    np.testing.assert_array_equal(per_vertex["position"], per_corner["position"])
    flat = rt.trace_refraction(origin, directions, [(sphere, 1.5, False)], [_ground(-2.0)])
    assert np.nanmax(np.abs(flat["position"] - per_vertex["position"])) > 1e-3  # the flag matters

    # a front-facing hit whose smooth normal leans away from the ray: Cycles' sharp
    # refraction sampler rejects dot(N, wi) <= 0, so the path ends there
    triangle = trimesh.Trimesh(vertices=[[-1, -1, 0], [1, -1, 0], [0, 1, 0]], faces=[[0, 1, 2]], process=False)
    leaning = np.tile(np.array([1.0, 0.0, -0.2]) / np.linalg.norm([1.0, 0.0, -0.2]), (3, 1))
    scene = rt.Scene([(triangle, 1.5, True, leaning)], [_ground(-1.0)])
    out = rt.trace_rays(scene, np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    assert not out["valid"][0] and out["reason"][0] == rt.REASON_SHADING_NORMAL
    # the same triangle flat-shaded just refracts (normal incidence) and lands below
    out = rt.trace_rays(rt.Scene([(triangle, 1.5)], [_ground(-1.0)]), np.array([[0.0, 0.0, 1.0]]),
                        np.array([[0.0, 0.0, -1.0]]))
    assert out["valid"][0] and out["interfaces"][0] == 1
    np.testing.assert_allclose(out["position"][0], [0.0, 0.0, -1.0], atol=1e-12)
