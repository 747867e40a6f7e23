"""The analytic refraction prior (ml/refraction/analytic.py) and the score verb (ml/eval/score.py).

References are independent of ml/: tests/reference_tracer.py on the meshes Blender exported
(slab, sphere), the exact sphere tracer of tests/synthetic_dataset.py, and plane geometry
written out here. Distances are in scene units; the test scene's camera is 6-7.5 units
away, so a pixel at 48x48 covers about 0.1 unit (1e-3 is 1 % of a pixel), the slab is
0.3 thick and the sphere's radius 0.7.

Measured when the bounds were set (ml/refraction/analytic.py defaults, 3 frames at 48x48):
- slab, IOR 1.5: 98.6 % of the 431 pixels that both the prior and the tracer call valid are
  within 1e-3 (median error 4e-7; the issue asks 99 %); the 6 misses: 3 rays meeting the
  wall within a pixel of the floor/wall crease, 3 exits within a pixel of the slab's bottom
  edge. Broken variants: no exit refinement 28.4 %, IOR read as 1.45 12.1 %, nearest-pixel
  reads 4.7 %.
- sphere, IOR 1.5: 94.6 % of 392 within 1e-2 (median 9e-4); nearest-pixel reads 0 %, no exit
  refinement 9.0 %, IOR 1.45 0.3 %.
- slab traced inside its own triangles (the export's glass_mesh, image_space/mesh_trace.py): 99.3 %
  of 440 within 1e-3; IOR 1.45 11.8 %, faces 0.05 out along their normals 0.9 %.
- sphere traced inside its 3968 triangles (through mesh_trace's boxes): 97.5 % of 393 within 1e-3 (its
  screen-space path 51.0 %).
"""

import math

import numpy as np
import pytest
import torch
from blender_scenes import export, write_scene
from reference_tracer import trace_refraction
from synthetic_dataset import perspective, pixel_rays, render_frame, write_synthetic_dataset
from blender_meshes import world_mesh

from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.formats import contract
from ssnrb.ml.refraction.analytic import (REASON_NO_HIT, REASON_OFF_SCREEN, REASON_OK, REASON_TIR, AnalyticOptions,
    analytic_refraction)
from ssnrb.formats.camera import camera_ray_directions
from ssnrb.formats.frames import (CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY, GLASS_INPUT_LAYOUT, SceneBounds,
    frame_arrays, layout_slice)
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.refraction.projection import project_to_ndc
from ssnrb.ml.eval.score import score

pytestmark = pytest.mark.usefixtures("one_torch_thread")

RESOLUTION = 48
IOR_CHANNEL = layout_slice(GLASS_INPUT_LAYOUT, "ior").start
COVERAGE_CHANNEL = layout_slice(GLASS_INPUT_LAYOUT, "coverage").start
SYNTHETIC_BOUNDS = SceneBounds((-2.5, -2.5, -0.05), (2.5, 2.5, 1.6))  # as synthetic_dataset's manifest


# -- exported scenes against the mesh tracer ----------------------------------------------------------

@pytest.fixture(scope="module", params=["slab", "sphere"])
def exported(request, tmp_path_factory):
    """One glass object exported by Blender (3 frames), its batch and the tracer's targets."""
    import bpy

    glass = request.param
    root = tmp_path_factory.mktemp(f"analytic_{glass}")
    blend = write_scene(root / "scene.blend", glass=(glass,), ior=1.5, orbit=True, texture="smooth")
    assert export(blend, root / "data", "--no-beauty", frames=3, res=RESOLUTION) == 0
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    glass_object = next(o for o in bpy.data.objects if o.ssnrb.role == "REFRACTIVE")
    mesh, smooth, normals = world_mesh(glass_object)
    opaque = [world_mesh(bpy.data.objects[name])[0] for name in ("Floor", "Wall")]
    frames = RefractionFrames(root / "data", "train", cache=False)
    batch = frames.batch(range(len(frames)))
    covered = batch["glass"][:, 0, COVERAGE_CHANNEL].numpy() > 0.5
    positions, valid = [], []
    for i in range(len(frames)):
        origin, directions = camera_ray_directions(batch["V"][i].double().numpy(), batch["P"][i].double().numpy(),
                                                   RESOLUTION, RESOLUTION)
        # the exact ray through the glass layer's hit point (Cycles jitters within the pixel)
        front = frames.bounds.denormalise(batch["glass"][i, 0, 0:3].double().numpy()).transpose(1, 2, 0)
        exact = (front - origin) / np.linalg.norm(front - origin, axis=-1, keepdims=True)
        directions = np.where(covered[i][..., None], exact, directions)
        traced = trace_refraction(origin, directions, [(mesh, 1.5, smooth, normals)], opaque)
        positions.append(np.nan_to_num(traced["position"]))
        valid.append(traced["valid"])
    return glass, batch, frames.bounds, covered, np.stack(positions), np.stack(valid)


def _fraction_within(exported, tolerance, options=None, batch=None):
    """Share of the pixels valid for both prior and tracer whose hit is within ``tolerance``."""
    _, default_batch, bounds, covered, target, target_valid = exported
    prior = analytic_refraction(default_batch if batch is None else batch, bounds, options)
    position = prior["position"].permute(0, 2, 3, 1).double().numpy()
    both = covered & target_valid & prior["valid"][:, 0].numpy()
    error = np.linalg.norm(position - target, axis=-1)[both]
    return float(np.mean(error < tolerance)), int(both.sum()), prior


def _with_ior(batch, ior):
    wrong = dict(batch)
    wrong["glass"] = batch["glass"].clone()
    covered = wrong["glass"][:, :, COVERAGE_CHANNEL] > 0.5
    wrong["glass"][:, :, IOR_CHANNEL] = torch.where(covered, ior - 1.0, 0.0)
    return wrong


def _screen_space(batch):
    """The batch without the glass object's triangles: the prior's screen-space path alone."""
    return {k: v for k, v in batch.items() if k != "glass_mesh"}


def test_prior_matches_the_mesh_tracer_on_exported_slab_and_sphere(exported):
    glass, full_batch, _, covered, _, target_valid = exported
    batch = _screen_space(full_batch)
    tolerance, bound = (1e-3, 0.975) if glass == "slab" else (1e-2, 0.90)
    fraction, pixels, prior = _fraction_within(exported, tolerance, batch=batch)
    print(f"{glass}: {fraction:.4f} of {pixels} within {tolerance}")
    assert pixels >= 0.8 * (covered & target_valid).sum() and pixels > 300
    assert fraction >= bound
    assert torch.isfinite(prior["position"]).all()
    # a per-frame function: each frame alone gives what it gets inside the batch
    for i in range(len(batch["V"])):
        alone = analytic_refraction({k: v[i:i + 1] for k, v in batch.items()}, exported[2])
        assert torch.equal(alone["reason"], prior["reason"][i:i + 1])
        assert torch.allclose(alone["position"], prior["position"][i:i + 1], atol=1e-5)
    # the bound fails when the method is broken: the IOR misread, the exit not refined, nearest reads
    for name, options, data in (("ior 1.45", None, _with_ior(batch, 1.45)),
                                ("no exit refinement", AnalyticOptions(exit_steps=0), batch),
                                ("nearest-pixel reads", AnalyticOptions(bilinear=False), batch)):
        broken, _, _ = _fraction_within(exported, tolerance, options, data)
        print(f"  broken ({name}): {broken:.4f}")
        assert broken < bound - 0.2, name


def test_prior_inside_the_exported_glass_mesh_matches_the_mesh_tracer(exported):
    """The export writes the glass object's triangles (contract.GLASS_MESH_FILE); with them the prior traces
    inside the object itself (image_space/mesh_trace.py) instead of reading its back surface."""
    glass, batch, _, covered, _, target_valid = exported
    # the slab's 12 triangles were written, and the sphere's 3968 (over BRUTE_FORCE_TRIANGLES: traced through boxes)
    triangles = int((batch["glass_mesh"][0, 0].abs().amax(dim=(-2, -1)) > 0).sum())
    assert triangles == (12 if glass == "slab" else 3968)
    tolerance, bound = 1e-3, (0.99 if glass == "slab" else 0.97)
    fraction, pixels, _ = _fraction_within(exported, tolerance)
    screen_space, _, _ = _fraction_within(exported, tolerance, batch=_screen_space(batch))
    print(f"{glass} inside its mesh: {fraction:.4f} of {pixels} within {tolerance} (screen space {screen_space:.4f})")
    assert fraction >= bound and fraction >= screen_space
    # broken: the IOR misread, or each face 0.05 units out along its normal (the slab is 0.3 thick)
    broken_ior, _, _ = _fraction_within(exported, tolerance, batch=_with_ior(batch, 1.45))
    moved = dict(batch)
    moved["glass_mesh"] = batch["glass_mesh"].clone()
    moved["glass_mesh"][..., 0:3, :] += 0.05 * batch["glass_mesh"][..., 3:6, :]
    broken_moved, _, _ = _fraction_within(exported, tolerance, batch=moved)
    print(f"  broken: IOR 1.45 {broken_ior:.4f}, faces moved out {broken_moved:.4f}")
    assert broken_ior < bound - 0.2 and broken_moved < bound - 0.2


# -- synthetic frames: exact sphere tracer and plane geometry ------------------------------------------

def _batch(frames_channels, glass_count, bounds):
    arrays = [frame_arrays(frame, glass_count, bounds) for frame in frames_channels]
    return {name: torch.from_numpy(np.stack([a[name] for a in arrays]).astype(np.float32)) for name in arrays[0]}


def _sphere_frame(state, resolution=32, texture_scale=2):
    channels, screen, meta, _ = render_frame(state, resolution, texture_scale)
    return {**channels, **screen, CAMERA_VIEW_KEY: np.asarray(meta["camera"]["view"]),
            CAMERA_PROJECTION_KEY: np.asarray(meta["camera"]["projection"])}


def _finite_and_consistent(prior):
    assert torch.isfinite(prior["position"]).all()
    assert torch.equal(prior["valid"], prior["reason"] == REASON_OK)


def test_glass_in_front_of_nothing_is_no_hit_and_finite():
    state = {"eye": [3.0, -3.5, 2.5], "target": [0.0, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.75, 0.62, 1.5)]}
    batch = _batch([_sphere_frame(state)], 1, SYNTHETIC_BOUNDS)
    batch["opaque"] = torch.zeros_like(batch["opaque"])  # no opaque geometry at all
    prior = analytic_refraction(batch, SYNTHETIC_BOUNDS)
    _finite_and_consistent(prior)
    glass = batch["glass_mask"] > 0.5
    reasons = prior["reason"][glass]
    assert glass.sum() > 50 and not prior["valid"].any()
    assert set(reasons.unique().tolist()) <= {REASON_NO_HIT, REASON_OFF_SCREEN}
    assert (reasons == REASON_NO_HIT).float().mean() > 0.5
    assert (prior["reason"][~glass] == REASON_NO_HIT).all()  # nothing seen outside the glass either


def test_exits_that_leave_the_screen_are_off_screen():
    """A ball lens at the image's left edge inverts what is behind it: many of its rays land
    beyond the edge (exact sphere tracer). Measured: 164 such pixels, all off-screen; 131
    landing on screen, 97 % ok."""
    state = {"eye": [0.0, -2.2, 1.6], "target": [0.95, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.7, 0.6, 1.5)]}
    frame = _sphere_frame(state, resolution=48)
    batch = _batch([frame], 1, SYNTHETIC_BOUNDS)
    prior = analytic_refraction(batch, SYNTHETIC_BOUNDS)
    _finite_and_consistent(prior)
    glass = batch["glass_mask"] > 0.5
    _, on_screen = project_to_ndc(batch["target_position"], batch["V"], batch["P"])
    traced = glass & (batch["target_valid"] > 0.5)
    leaves = traced & ~on_screen
    stays = traced & on_screen
    off = (prior["reason"][leaves] == REASON_OFF_SCREEN).float().mean()
    ok = (prior["reason"][stays] == REASON_OK).float().mean()
    print(f"off-screen targets {int(leaves.sum())}: {float(off):.3f} off-screen; on-screen {int(stays.sum())}: "
          f"{float(ok):.3f} ok")
    assert leaves.sum() > 50 and stays.sum() > 50
    assert off > 0.9 and ok > 0.9


def _wedge_frame(ior: float, resolution: int = 48):
    """Glass between the plane z = 1 (front, facing the camera) and z = -0.5 + 0.7 x (back,
    tilted 35 degrees), seen from above; a floor at z = -6. Inside, a ray meets the back at
    about 35 degrees: past the critical angle for IOR 2.5 (23.6), so it reflects, and the
    reflection meets the front at about 70 degrees, past it again."""
    from synthetic_dataset import look_at_view

    view = look_at_view([0.0, -0.5, 8.0], [0.0, 0.0, 0.0])
    projection = perspective(math.radians(90.0), 1.0, 0.1, 50.0)
    origin, directions = pixel_rays(view, projection, resolution, resolution)
    channels = {name: np.zeros((resolution, resolution)) for name in contract.channel_names(contract.gbuffer_groups(1))}

    def put(group, values):
        for i, axis in enumerate("xyz"):
            channels[f"{group}.{axis}"] = values[..., i]

    t_front = (1.0 - origin[2]) / directions[..., 2]
    front = origin + t_front[..., None] * directions
    back_plane = np.array([0.7, 0.0, -1.0])  # back_plane . p = 0.5, outward normal along it
    t_back = (0.5 - back_plane @ origin) / (directions @ back_plane)
    back = origin + t_back[..., None] * directions
    covered = (np.abs(front[..., 0]) < 6.0) & (np.abs(front[..., 1]) < 3.0) & (t_back > t_front)
    mask = covered[..., None]
    put("glass0.front.position", front * mask)
    put("glass0.front.normal", np.broadcast_to([0.0, 0.0, 1.0], front.shape) * mask)
    put("glass0.back.position", back * mask)
    put("glass0.back.normal", np.broadcast_to(back_plane / np.linalg.norm(back_plane), back.shape) * mask)
    channels["glass0.ior"] = ior * covered
    channels["glass0.coverage"] = covered.astype(float)
    t_floor = (-6.0 - origin[2]) / directions[..., 2]
    put("opaque.position", origin + t_floor[..., None] * directions)
    put("opaque.normal", np.broadcast_to([0.0, 0.0, 1.0], front.shape))
    channels["opaque.coverage"] = np.ones((resolution, resolution))
    frame = {name: values.astype(np.float32) for name, values in channels.items()}
    frame.update({f"screen.albedo.{c}": np.zeros((resolution, resolution), np.float32) for c in "rgb"})
    frame[CAMERA_VIEW_KEY], frame[CAMERA_PROJECTION_KEY] = view, projection
    # the pixels whose reflected ray meets the front inside the glass (x of the entry in [0, 1])
    return frame, covered & (front[..., 0] >= 0.0) & (front[..., 0] <= 1.0)


def test_total_internal_reflection_is_marked_after_the_bounded_retries():
    bounds = SceneBounds((-8.0, -8.0, -7.0), (8.0, 8.0, 3.0))
    frame, trapped = _wedge_frame(2.5)
    batch = _batch([frame], 1, bounds)
    trapped = torch.from_numpy(trapped)[None, None]
    assert trapped.sum() > 20
    for retries in (0, 1):  # TIR at the back; then again at the front after one reflection
        prior = analytic_refraction(batch, bounds, AnalyticOptions(tir_retries=retries))
        _finite_and_consistent(prior)
        share = (prior["reason"][trapped] == REASON_TIR).float().mean()
        print(f"retries {retries}: {float(share):.3f} of {int(trapped.sum())} marked TIR")
        assert share > 0.9
    prior = analytic_refraction(batch, bounds)  # default retries: finite whatever the outcome
    _finite_and_consistent(prior)
    # IOR 1.2: critical angle 56 degrees, the 35-degree back face refracts: no TIR there
    gentle = analytic_refraction(_batch([_wedge_frame(1.2)[0]], 1, bounds), bounds, AnalyticOptions(tir_retries=0))
    assert (gentle["reason"][trapped] == REASON_TIR).float().mean() < 0.05


def test_overlapping_glass_is_chained_whatever_the_layer_order():
    """Two balls, one behind the other on screen. The chained pixels are those whose exact
    target moves (> 0.05) when the back ball is taken away: their paths cross four interfaces.
    Measured at 64x64: 17 chained pixels, 59 % within 5e-2 of the exact target (median
    2.3e-2: two ball lenses magnify the exit errors twice); with the front ball alone the
    median error is 0.81."""
    state = {"eye": [0.0, -5.0, 0.9], "target": [0.0, 0.0, 0.6],
             "spheres": [(0.0, -0.5, 0.7, 0.45, 1.5), (0.1, 0.45, 0.7, 0.45, 1.33)]}
    batch = _batch([_sphere_frame(state, resolution=64)], 2, SYNTHETIC_BOUNDS)
    front_only = _batch([_sphere_frame(dict(state, spheres=state["spheres"][:1]), resolution=64)], 1,
                        SYNTHETIC_BOUNDS)
    prior = analytic_refraction(batch, SYNTHETIC_BOUNDS)
    _finite_and_consistent(prior)
    swapped = dict(batch, glass=batch["glass"].flip(1))
    again = analytic_refraction(swapped, SYNTHETIC_BOUNDS)
    assert torch.allclose(prior["position"], again["position"], atol=1e-5)
    assert torch.equal(prior["reason"], again["reason"])
    both = (batch["glass"][:, :, COVERAGE_CHANNEL] > 0.5).all(dim=1, keepdim=True)
    moved = (batch["target_position"] - front_only["target_position"]).norm(dim=1, keepdim=True) > 0.05
    chained = both & moved & (batch["target_valid"] > 0.5) & (front_only["target_valid"] > 0.5)
    error = (prior["position"] - batch["target_position"]).norm(dim=1, keepdim=True)[chained]
    alone = analytic_refraction(dict(batch, glass=batch["glass"][:, :1]), SYNTHETIC_BOUNDS)
    error_alone = (alone["position"] - batch["target_position"]).norm(dim=1, keepdim=True)[chained]
    print(f"chained: {int(chained.sum())} pixels, {float((error < 5e-2).float().mean()):.3f} within 5e-2, median "
          f"{float(error.median()):.2e}; front layer alone: median {float(error_alone.median()):.2e}")
    assert chained.sum() >= 12
    assert (error < 5e-2).float().mean() > 0.45 and float(error.median()) < 0.05
    assert float(error_alone.median()) > 10 * float(error.median())


def test_intersecting_glass_objects_refract_at_every_interface():
    """Two balls that interpenetrate: inside the first the ray meets the second's front. As in
    Cycles (and the exact tracer), each interface is air to glass. Measured at 48x48: 24
    pixels through both, 71 % within 1e-2, 88 % within 5e-2; as if the second ball were not
    there 0 % within 5e-2."""
    state = {"eye": [0.0, -5.0, 1.8], "target": [0.0, 0.0, 0.6],
             "spheres": [(0.0, -0.5, 0.7, 0.45, 1.5), (0.1, 0.45, 0.7, 0.6, 1.33)]}
    batch = _batch([_sphere_frame(state, resolution=48)], 2, SYNTHETIC_BOUNDS)
    front_only = _batch([_sphere_frame(dict(state, spheres=state["spheres"][:1]), resolution=48)], 1,
                        SYNTHETIC_BOUNDS)
    prior = analytic_refraction(batch, SYNTHETIC_BOUNDS)
    _finite_and_consistent(prior)
    both = (batch["glass"][:, :, COVERAGE_CHANNEL] > 0.5).all(dim=1, keepdim=True)
    moved = (batch["target_position"] - front_only["target_position"]).norm(dim=1, keepdim=True) > 0.05
    through = both & moved & (batch["target_valid"] > 0.5) & prior["valid"]
    error = (prior["position"] - batch["target_position"]).norm(dim=1, keepdim=True)[through]
    alone = analytic_refraction(dict(batch, glass=batch["glass"][:, :1]), SYNTHETIC_BOUNDS)
    error_alone = (alone["position"] - batch["target_position"]).norm(dim=1, keepdim=True)[through]
    print(f"intersecting: {int(through.sum())} pixels, {float((error < 1e-2).float().mean()):.3f} within 1e-2, "
          f"{float((error < 5e-2).float().mean()):.3f} within 5e-2; second ball ignored: "
          f"{float((error_alone < 5e-2).float().mean()):.3f}")
    assert through.sum() >= 15
    assert (error < 5e-2).float().mean() > 0.7
    assert (error_alone < 5e-2).float().mean() < 0.2


def test_a_ray_passing_behind_a_silhouette_hits_nothing(monkeypatch):
    """Rays that go away from the camera just behind an opaque ball's outline and miss the ball (checked against
    the exact sphere), at 48 px: nothing else is in the scene, so none hits. At a silhouette pixel
    the ball's tangent plane is grazing and its hit radius (pixel footprint / |cos|) up to 4 footprints, so a ray
    that crosses that plane behind the edge would count as a hit; the cap of SILHOUETTE_REACH footprints there
    stops that. Measured: 0.05 % of 2000 rays hit with the cap, 15.7 % without (reach 4: no cap)."""
    from ssnrb.image_space import analytic_prior
    from ssnrb.image_space.analytic_prior import trace_to_opaque

    centre, radius = np.array([0.0, 0.0, 0.75]), 0.9
    inputs, eye = _opaque_ball_frame(48, tuple(centre), radius)
    rng = np.random.default_rng(0)
    view = (centre - eye) / np.linalg.norm(centre - eye)
    outward = rng.normal(size=(2000, 3))
    outward -= (outward @ view)[:, None] * view
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    # away from the camera, leaning in towards the ball by ``lean``: p(s) = centre + (miss - lean s) outward + s view
    # passes the ball's outline plane (s = 0) at ``miss`` from its centre, just far enough out to clear it
    lean = rng.uniform(0.1, 0.4, len(outward))
    miss = (1.0 + lean ** 2 / 2 + rng.uniform(0.01, 0.08, len(outward))) * radius
    direction = view - lean[:, None] * outward
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    origins = centre + (miss + 1.5 * lean)[:, None] * outward - 1.5 * view
    along = ((centre - origins) * direction).sum(1)
    closest = np.linalg.norm(origins + np.maximum(along, 0)[:, None] * direction - centre, axis=1)
    assert (closest > radius).all()  # the exact answer: every ray misses

    def hit_share():
        hit, _ = trace_to_opaque(inputs, SYNTHETIC_BOUNDS, origins.astype(np.float32), direction.astype(np.float32))
        return float(hit.mean())

    capped = hit_share()
    monkeypatch.setattr(analytic_prior, "SILHOUETTE_REACH", 4.0)
    uncapped = hit_share()
    print(f"{len(origins)} rays: {capped:.4f} hit with the silhouette cap, {uncapped:.4f} without")
    assert capped <= 0.01
    assert uncapped >= 0.1


def _opaque_ball_frame(resolution, centre=(0.0, 0.0, 0.75), radius=0.9):
    """A synthetic frame whose only opaque surface is a ball (its G-buffer from the exact ray-sphere hits), the
    glass sphere far out of view; -> (generator_inputs' arrays, the camera's eye)."""
    from synthetic_dataset import intersect_sphere

    from ssnrb.formats.frames import generator_inputs

    state = {"eye": [3.0, -3.5, 2.5], "target": [0.0, 0.0, 0.5], "spheres": [(40.0, 40.0, 0.75, 0.62, 1.5)]}
    frame = _sphere_frame(state, resolution, 1)
    origin, directions = pixel_rays(frame[CAMERA_VIEW_KEY], frame[CAMERA_PROJECTION_KEY], resolution, resolution)
    t_near, _ = intersect_sphere(np.broadcast_to(origin, directions.shape), directions, np.asarray(centre), radius)
    hit = ~np.isnan(t_near) & (t_near > 0)
    position = origin + np.nan_to_num(t_near)[..., None] * directions
    normal = (position - np.asarray(centre)) / radius
    view_z = (np.concatenate([position, np.ones(hit.shape + (1,))], -1) @ frame[CAMERA_VIEW_KEY].T)[..., 2]
    for i, axis in enumerate(contract.XYZ):
        frame[f"opaque.position.{axis}"] = position[..., i] * hit
        frame[f"opaque.normal.{axis}"] = normal[..., i] * hit
    frame["opaque.depth"], frame["opaque.coverage"] = -view_z * hit, hit.astype(float)
    return generator_inputs(frame, 1, SYNTHETIC_BOUNDS), np.asarray(state["eye"])


def test_the_march_hits_a_curved_surface_between_two_pixels_planes():
    """Rays aimed at an opaque ball's visible side at grazing angles (about 70 degrees from the normal), at 48 px:
    on a curved surface a ray often passes from in front of one pixel's tangent plane to behind the next pixel's
    within a step, crossing neither; the march counts that seam as a crossing. Measured when set: 99.5 % of 382
    rays within 0.05 of the exact hit and 100 % hit (98.2 % before the silhouette cap); without seam crossings (the
    ablation) 92.7 % and 93.2 % (the rest pass through the ball)."""
    from ssnrb.image_space.analytic_prior import trace_to_opaque

    centre, radius = np.array([0.0, 0.0, 0.75]), 0.9
    inputs, eye = _opaque_ball_frame(48, tuple(centre), radius)
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(4000, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    towards_eye = eye - (centre + radius * normal)
    facing = (towards_eye * normal).sum(1) > 0.3 * np.linalg.norm(towards_eye, axis=1)
    normal = normal[facing][:600]
    target = centre + radius * normal
    tangent = rng.normal(size=normal.shape)
    tangent -= (tangent * normal).sum(1, keepdims=True) * normal
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    outward = normal + 3.0 * tangent
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    seen = ((eye - target) * outward).sum(1) > 0  # the ray comes from the camera's side: its path is on screen
    target, outward = target[seen], outward[seen]
    origins, directions = (target + 0.8 * outward).astype(np.float32), (-outward).astype(np.float32)

    def scores(options=None):
        hit, position = trace_to_opaque(inputs, SYNTHETIC_BOUNDS, origins, directions, options)
        close = hit & (np.linalg.norm(position - target, axis=1) < 0.05)
        return float(close.mean()), float(hit.mean())

    within, hits = scores()
    broken_within, broken_hits = scores(AnalyticOptions(seam_crossings=False))
    print(f"{len(target)} rays: {within:.4f} within 0.05, {hits:.4f} hit; without seams {broken_within:.4f}, "
          f"{broken_hits:.4f}")
    assert len(target) > 300
    assert within >= 0.97 and hits >= 0.99
    assert broken_within < 0.94 and broken_hits < 0.96


def _count_skips(monkeypatch, owner, name) -> list:
    """Wrap the skip test ``owner.name`` (a bool per ray-chunk) to record (skipped, asked) per call."""
    real, counts = getattr(owner, name), []

    def counted(self, *args):
        answer = real(self, *args)
        counts.append((int(answer.sum()), len(answer)))
        return answer

    monkeypatch.setattr(owner, name, counted)
    return counts


def test_skipping_steps_in_front_of_the_opaque_surface_changes_nothing(exported, monkeypatch):
    """The march skips the steps of a segment inside glass, and of a reflection ray, that stay farther in front
    of every opaque surface point under their screen box than its footprint test reaches (analytic_prior
    _Buffers.in_front_of_opaque, a min-depth pyramid): the prior and the reflection trace give exactly what they
    give marching every step, and most steps inside the glass are skipped."""
    from ssnrb.image_space import analytic_prior

    _, batch, bounds, covered, _, _ = exported
    inputs = {k: v.numpy() for k, v in _screen_space(batch).items()}
    rng = np.random.default_rng(1)
    glass_points = bounds.denormalise(batch["glass"][0, 0, 0:3].numpy()).transpose(1, 2, 0)[covered[0]]
    glass_points = np.repeat(glass_points, 4, axis=0)  # four rays in random directions from each glass pixel
    origins = (glass_points + rng.normal(0, 0.02, glass_points.shape)).astype(np.float32)
    directions = rng.normal(size=origins.shape).astype(np.float32)
    one_frame = {k: v[:1] for k, v in inputs.items()}

    def run():
        prior = analytic_prior.analytic_refraction(inputs, bounds)
        return prior, analytic_prior.trace_to_opaque(one_frame, bounds, origins, directions)

    skipped = _count_skips(monkeypatch, analytic_prior._Buffers, "in_front_of_opaque")
    (prior, (hit, position)) = run()
    share = sum(s for s, _ in skipped) / sum(n for _, n in skipped)
    monkeypatch.setattr(analytic_prior._Buffers, "in_front_of_opaque",
                        lambda self, frame, *rest: np.zeros(len(frame), bool))
    (every, (hit_every, position_every)) = run()
    print(f"skipped {share:.3f} of the culled marches' ray-chunks; {int(hit.sum())} of {len(hit)} reflection rays hit")
    for name in ("position", "valid", "reason"):
        assert np.array_equal(prior[name], every[name])
    assert np.array_equal(hit, hit_every) and np.array_equal(position, position_every)
    assert hit.sum() > 100
    assert share > 0.5


def test_many_glass_objects_skip_nothing_they_could_hit_and_split_nowhere(monkeypatch):
    """Six balls, two of them interpenetrating one behind the other: a segment inside one ball skips the steps
    under which no glass front but its own ball's lies (the glass pyramid, _Buffers.no_glass_but), and the rays that
    go on into another ball are traced all together, not per thread's slice. The answers equal marching every step,
    and one thread's (exactly). Measured at 96x96: 0.45 of the in-glass ray-chunks in front of the opaque surface
    skipped (the rest lie under tiles another front shares), 58 rays in the second round; skipping wherever the
    opaque surface is out of reach (ignoring the other balls) changes 98 pixels' reasons."""
    from ssnrb.image_space import analytic_prior

    spheres = [(0.0, -0.5, 0.7, 0.45, 1.5), (0.1, 0.45, 0.7, 0.6, 1.33)]  # interpenetrating, one behind the other
    spheres += [(x, y, 0.32, 0.27, 1.5) for x in (-1.2, 1.2) for y in (-1.2, 1.0)]
    state = {"eye": [0.0, -5.0, 1.8], "target": [0.0, 0.0, 0.6], "spheres": spheres}
    inputs = {k: v.numpy() for k, v in _batch([_sphere_frame(state, resolution=96)], len(spheres),
                                             SYNTHETIC_BOUNDS).items()}
    monkeypatch.setattr(analytic_prior, "MIN_RAYS_PER_TASK", 64)  # several slices per thread at this size
    skipped = _count_skips(monkeypatch, analytic_prior._Buffers, "no_glass_but")
    rounds = []
    real_traverse = analytic_prior._traverse
    monkeypatch.setattr(analytic_prior, "_traverse", lambda tracer, rays, onward, part: (
        rounds.append(len(part)), real_traverse(tracer, rays, onward, part))[1])
    culled = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS, threads=2)
    one_thread = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS, threads=1)
    monkeypatch.setattr(analytic_prior._Buffers, "no_glass_but", lambda self, frame, *rest: np.zeros(len(frame), bool))
    every = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS, threads=2)
    share = sum(s for s, _ in skipped) / max(sum(n for _, n in skipped), 1)
    onward = [n for n in rounds if n < 64]
    print(f"skipped {share:.3f} of the in-glass ray-chunks in front of the opaque surface; ray slices {rounds}")
    for name in ("position", "valid", "reason"):
        assert np.array_equal(culled[name], every[name]) and np.array_equal(culled[name], one_thread[name])
    assert share > 0.25
    assert onward, "no ray went on into a second ball: the scene tests nothing"


def test_degenerate_buffers_stay_finite():
    """Zero normals, glass coinciding with the opaque surface, a camera at the glass: no NaN."""
    state = {"eye": [3.0, -3.5, 2.5], "target": [0.0, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.75, 0.62, 1.5)]}
    batch = _batch([_sphere_frame(state)], 1, SYNTHETIC_BOUNDS)
    normals = layout_slice(GLASS_INPUT_LAYOUT, "front.normal")
    broken = dict(batch, glass=batch["glass"].clone())
    broken["glass"][:, :, normals] = 0.0
    broken["glass"][:, :, layout_slice(GLASS_INPUT_LAYOUT, "back.position")] = \
        broken["glass"][:, :, layout_slice(GLASS_INPUT_LAYOUT, "front.position")]
    prior = analytic_refraction(broken, SYNTHETIC_BOUNDS)
    _finite_and_consistent(prior)


# -- the score verb -------------------------------------------------------------------------------------

def _listing(folder):
    return sorted((str(p.relative_to(folder)), p.stat().st_mtime_ns) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("score")
    write_synthetic_dataset(root / "spheres", frames=20, resolution=16, texture_scale=2)
    write_synthetic_dataset(root / "train_only", frames=8, resolution=16, texture_scale=2)  # no val, no test
    write_synthetic_dataset(root / "no_glass", frames=10, resolution=16, texture_scale=2,
                            spheres=((40.0, 40.0, 0.75, 0.62, 1.5),))  # the sphere is out of view
    write_synthetic_dataset(root / "other", frames=10, resolution=16, texture_scale=2,
                            spheres=((0.3, 0.2, 0.7, 0.5, 1.4),))
    return root


def test_score_of_the_references_and_a_run_on_another_dataset(datasets, tmp_path, capsys):
    from ssnrb.ml.train.train_generator import train

    run = tmp_path / "run"
    train(datasets / "spheres", method="ssnrb", steps=5, out_dir=run, size="xs", device="cpu", batch_size=2,
          progress=False, val_every=5, checkpoint_every=5)
    before = _listing(datasets / "other")
    result = score(datasets / "other", [run], timing_repeats=1)
    assert _listing(datasets / "other") == before  # nothing written into the dataset
    rows = {row["name"]: row for row in result["rows"]}
    assert list(rows) == ["run", "analytic", "identity", "oracle"]
    assert any("trained on another dataset" in note for note in rows["run"]["notes"])
    assert rows["oracle"]["r_l1"] == 0.0
    assert rows["analytic"]["albedo_l1"] < 0.75 * rows["identity"]["albedo_l1"]  # measured 0.092 vs 0.156 at 16x16
    for row in result["rows"]:
        assert math.isfinite(row["albedo_l1"]) and row["ms_per_frame"] > 0
        assert sum(row["reasons"].values()) == pytest.approx(1.0)
    assert rows["identity"]["reasons"]["ok"] == 1.0
    # the run folder and its own checkpoint share a name; each keeps its own row, with the same numbers
    (checkpoint,) = sorted(run.glob("step_*.json"))[-1:]
    pair = score(datasets / "other", [run, checkpoint], methods=[], timing_repeats=1)["rows"]
    assert [row["name"] for row in pair] == ["run", "run (2)"]
    assert pair[0]["albedo_l1"] == pair[1]["albedo_l1"] == rows["run"]["albedo_l1"]
    out = tmp_path / "score.json"
    assert main(["score", str(datasets / "other"), "--method", "analytic", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| analytic |" in printed and out.is_file() and "oracle" not in printed.split("|---")[1]


def test_score_bad_inputs(datasets, tmp_path, capsys):
    with pytest.raises(SsnrbError, match="'test' split has no finished frames"):
        score(datasets / "train_only")
    foreign = tmp_path / "not_a_run"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    with pytest.raises(SsnrbError, match="no checkpoint"):
        score(datasets / "spheres", [foreign])
    before = _listing(datasets / "no_glass")
    empty = score(datasets / "no_glass", timing_repeats=1)
    assert empty["glass_pixels"] == 0 and "no glass pixel" in empty["empty"]
    assert all(row["albedo_l1"] is None and row["reasons"] is None for row in empty["rows"])
    assert _listing(datasets / "no_glass") == before
    assert main(["score", str(datasets / "train_only")]) == 1
    assert "error:" in capsys.readouterr().err
    inside = datasets / "spheres" / "score.json"
    assert main(["score", str(datasets / "spheres"), "--json", str(inside)]) == 1
    assert "never writes into a dataset" in capsys.readouterr().err and not inside.exists()


def test_many_glass_layers_hold_their_covered_rows_only_and_answer_as_per_pixel_tables(monkeypatch):
    """With several glass layers (one per object, each covering a little of the image) the tracer's glass tables hold
    one row per covered pixel of a layer, not layers x pixels (analytic_prior._Buffers.glass_slot): 30 balls at
    64x64 hold under 1 % of those rows, and the prior is the same, to the bit, as with a row per pixel of each layer."""
    from ssnrb.image_space import analytic_prior

    spheres = [(-1.5 + 0.6 * (i % 6), -1.2 + 0.6 * (i // 6), 0.25, 0.2, 1.5 if i % 2 else 1.33) for i in range(30)]
    state = {"eye": [0.0, -5.0, 2.4], "target": [0.0, 0.0, 0.3], "spheres": spheres}
    inputs = {k: v.numpy() for k, v in _batch([_sphere_frame(state, resolution=64)], len(spheres),
                                             SYNTHETIC_BOUNDS).items()}
    from ssnrb.formats.frames import GLASS_INPUT_LAYOUT, layout_slice

    coverage = inputs["glass"][:, :, layout_slice(GLASS_INPUT_LAYOUT, "coverage")] > 0.5  # (N, L, 1, H, W)
    covered = int(coverage.sum())
    buffers = analytic_prior._Buffers(analytic_prior._batched(inputs), SYNTHETIC_BOUNDS)
    assert buffers.front.shape[0] == buffers.back.shape[0] == covered + 1
    assert buffers.front.shape[0] < 0.01 * len(spheres) * 64 * 64
    compact = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
    monkeypatch.setattr(analytic_prior, "PER_PIXEL_GLASS_LAYERS", len(spheres))
    assert analytic_prior._Buffers(analytic_prior._batched(inputs), SYNTHETIC_BOUNDS).front.shape[0] == \
        len(spheres) * 64 * 64
    per_pixel = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
    valid_glass = int((np.asarray(compact["valid"]).reshape(-1) > 0.5)[coverage.any(1).reshape(-1)].sum())
    print(f"{covered} covered glass rows of {len(spheres) * 64 * 64}; {valid_glass} glass pixels valid")
    assert valid_glass > 0.5 * covered
    for name in ("position", "valid", "reason"):
        assert np.array_equal(compact[name], per_pixel[name])


def test_depth_peel_inputs_give_the_per_object_prior(monkeypatch):
    """The prior of a frame whose glass comes as depth peels with each peel's object (generator_inputs of a packed
    frame: ``glass`` (K, ...), ``glass_slot``) equals, to the bit, the prior of the same frame's per-object layers;
    30 balls, some overlapping on screen, so several peels and rays going on into other balls. Both ways of
    finding a layer's pixel among the tables (a map where layers x pixels is small, else a search of the peels
    covering it, as at 1920x1080 with many objects) give it."""
    from ssnrb.image_space import analytic_prior
    from ssnrb.image_space.glass_slots import glass_peels

    spheres = [(-1.5 + 0.5 * (i % 7), -1.2 + 0.55 * (i // 7), 0.3 + 0.1 * (i % 3), 0.28, 1.5 if i % 2 else 1.33)
               for i in range(30)]
    state = {"eye": [0.0, -5.0, 2.4], "target": [0.0, 0.0, 0.3], "spheres": spheres}
    inputs = {k: v.numpy() for k, v in _batch([_sphere_frame(state, resolution=64)], len(spheres),
                                             SYNTHETIC_BOUNDS).items()}
    peels, slots = glass_peels(inputs["glass"])
    assert peels.shape[1] >= 2 and peels.shape[1] < len(spheres) // 4
    per_object = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
    packed = analytic_prior.analytic_refraction({**inputs, "glass": peels, "glass_slot": slots}, SYNTHETIC_BOUNDS)
    assert analytic_prior._Buffers(analytic_prior._batched(inputs), SYNTHETIC_BOUNDS).glass_map is not None
    monkeypatch.setattr(analytic_prior, "GLASS_MAP_LIMIT", 0)
    assert analytic_prior._Buffers(analytic_prior._batched(inputs), SYNTHETIC_BOUNDS).glass_map is None
    searched = analytic_prior.analytic_refraction({**inputs, "glass": peels, "glass_slot": slots}, SYNTHETIC_BOUNDS)
    searched_objects = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
    assert (per_object["reason"] == 0).sum() > 200
    for name in ("position", "valid", "reason"):
        for other in (packed, searched, searched_objects):
            assert np.array_equal(per_object[name], other[name]), name
