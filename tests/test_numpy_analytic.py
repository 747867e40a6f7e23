"""The numpy analytic prior (ssnrb_addon/numpy_analytic.py) equals the torch one (ml/refraction/analytic.py).

The torch prior is itself tested against a mesh ray tracer and exact sphere tracers
(tests/test_analytic.py); here it is the reference. Both run in float32, so a pixel whose
ray grazes a decision (a crossing test, a TIR threshold) can flip between them: the masks
and reasons must agree on >= 99.9 % of glass pixels, the positions within 1e-4 world units
where both call a pixel valid, and the 9 prior channels within 1e-4 where the reasons agree.
Measured when written: no pixel differed (2470 synthetic, 585 slab, 449 sphere glass pixels)
except 2 of 432 on the ball lens at the image edge (torch float32 says off-screen, numpy and
torch float64 ok); max position error 1.7e-5, prior channels 7.6e-6. With nearest-pixel
reads forced into the numpy twin 7 of these tests fail (187 of 2470 synthetic pixels differ).
"""

import numpy as np
import pytest
import torch
from blender_scenes import export, write_scene
from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from test_analytic import SYNTHETIC_BOUNDS, _batch, _sphere_frame, _wedge_frame

from ssnrb.formats.frames import generator_inputs, SceneBounds
from ssnrb.formats.refraction_prior import (PRIOR_CHANNELS, REASON_NO_HIT, REASON_OFF_SCREEN, REASON_OK, REASON_TIR,
    AnalyticOptions)
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.refraction import analytic as torch_analytic
from ssnrb.ml.refraction import prior as torch_prior
from ssnrb.ml.refraction.projection import project_to_ndc
from ssnrb.ssnrb_addon import numpy_analytic

pytestmark = pytest.mark.usefixtures("one_torch_thread")

POSITION_TOLERANCE = 1e-4
AGREEMENT = 0.999


def _numpy_inputs(batch):
    return {name: batch[name].numpy() for name in ("opaque", "glass", "V", "P")}


def _compare(batch, bounds, options=None, label="", agreement=AGREEMENT):
    """numpy vs torch on a batch: asserts the bounds above; -> (pixels differing, glass pixels, max error).

    A pixel whose reason or validity differs must be a borderline one: where torch's own
    float32 and float64 runs disagree too.
    """
    expected = torch_analytic.analytic_refraction(batch, bounds, options)
    got = numpy_analytic.analytic_refraction(_numpy_inputs(batch), bounds, options)
    assert got["position"].dtype == np.float32 and got["reason"].dtype == np.int64 and got["valid"].dtype == bool
    assert got["position"].shape == tuple(expected["position"].shape)
    glass = batch["glass_mask"].numpy() > 0.5
    reason, valid = expected["reason"].numpy(), expected["valid"].numpy()
    differ = ((reason != got["reason"]) | (valid != got["valid"])) & glass
    both = (valid & got["valid"])[:, 0]
    error = np.abs(expected["position"].numpy() - got["position"]).max(axis=1)[both]
    worst = float(error.max()) if error.size else 0.0
    print(f"{label}: {int(differ.sum())} of {int(glass.sum())} glass pixels differ in reason or validity; "
          f"max position error {worst:.2e} on {int(both.sum())} valid pixels")
    assert glass.sum() > 50 and both.sum() > 0
    assert differ.sum() <= (1.0 - agreement) * glass.sum()
    if differ.any():
        double = {k: (v.double() if v.is_floating_point() else v) for k, v in batch.items()}
        borderline = torch_analytic.analytic_refraction(double, bounds, options)["reason"].numpy() != reason
        assert borderline[differ].all(), "numpy and torch differ on a pixel where torch's float32 and float64 agree"
    assert worst <= POSITION_TOLERANCE
    assert np.array_equal(reason[~glass], got["reason"][~glass])  # outside glass: the opaque point, exactly
    assert np.isfinite(got["position"]).all()
    assert np.array_equal(got["valid"], got["reason"] == REASON_OK)
    return int(differ.sum()), int(glass.sum()), worst


def _compare_prior(batch, bounds):
    expected = torch_prior.prior_channels(batch, bounds).numpy()
    got = numpy_analytic.prior_channels(_numpy_inputs(batch), bounds)
    assert got.dtype == np.float32 and got.shape == expected.shape and got.shape[1] == PRIOR_CHANNELS
    same_reason = (expected[:, 5:] == got[:, 5:]).all(axis=1, keepdims=True)  # valid + one-hot reasons
    assert same_reason.mean() >= AGREEMENT
    difference = np.abs(expected - got)[np.broadcast_to(same_reason, got.shape)]
    print(f"prior channels: max difference {float(difference.max()):.2e}")
    assert float(difference.max()) <= 1e-4


def test_numpy_prior_equals_torch_on_the_synthetic_dataset(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch(range(len(frames)))
    _compare(batch, frames.bounds, label="synthetic, two spheres")
    _compare_prior(batch, frames.bounds)
    # the nearest-read ablation takes other branches. Not held here: tap_planes=False, whose
    # bilinear-mean planes are ill-conditioned at silhouettes (its torch float32 result moves by
    # up to 0.16 from float64 on these frames; numpy vs torch 2 pixels' reasons and 1e-2)
    _compare(batch, frames.bounds, AnalyticOptions(bilinear=False), label="nearest-pixel reads")


def test_one_frame_of_generator_inputs_is_a_batch_of_one(synthetic_dataset):
    """What the Blender preview passes: generator_inputs' arrays of one frame, no batch axis."""
    from ssnrb.formats import contract
    from ssnrb.formats.frames import load_frame

    manifest = contract.read_manifest(synthetic_dataset)
    bounds = SceneBounds.from_manifest(manifest)
    inputs = generator_inputs(load_frame(synthetic_dataset, 3, manifest), len(manifest["glass"]), bounds)
    alone = numpy_analytic.prior_channels(inputs, bounds)
    batched = numpy_analytic.prior_channels({k: v[None] for k, v in inputs.items()}, bounds)
    assert alone.shape == (1, PRIOR_CHANNELS) + inputs["opaque"].shape[-2:]
    assert np.array_equal(alone, batched)


@pytest.fixture(scope="module", params=["slab", "sphere"])
def exported_batch(request, tmp_path_factory):
    """Three frames of one glass object exported by Blender at 48x48 (as tests/test_analytic.py)."""
    root = tmp_path_factory.mktemp(f"numpy_analytic_{request.param}")
    blend = write_scene(root / "scene.blend", glass=(request.param,), ior=1.5, orbit=True, texture="smooth")
    assert export(blend, root / "data", "--no-beauty", frames=3, res=48) == 0
    frames = RefractionFrames(root / "data", "train", cache=False)
    return request.param, frames.batch(range(len(frames))), frames.bounds


def test_numpy_prior_equals_torch_on_exported_frames(exported_batch):
    glass, batch, bounds = exported_batch
    _compare(batch, bounds, label=f"exported {glass}")
    _compare_prior(batch, bounds)


# -- the failure cases of tests/test_analytic.py, through the numpy version --------------------------

def test_glass_in_front_of_nothing_is_no_hit():
    state = {"eye": [3.0, -3.5, 2.5], "target": [0.0, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.75, 0.62, 1.5)]}
    inputs = generator_inputs(_sphere_frame(state), 1, SYNTHETIC_BOUNDS)
    inputs["opaque"] = np.zeros_like(inputs["opaque"])  # no opaque geometry at all
    prior = numpy_analytic.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
    glass = inputs["glass_mask"][None] > 0.5
    reasons = prior["reason"][glass]
    assert glass.sum() > 50 and not prior["valid"].any() and np.isfinite(prior["position"]).all()
    assert set(np.unique(reasons).tolist()) <= {REASON_NO_HIT, REASON_OFF_SCREEN}
    assert (reasons == REASON_NO_HIT).mean() > 0.5
    assert (prior["reason"][~glass] == REASON_NO_HIT).all()
    expected = torch_analytic.analytic_refraction({k: torch.from_numpy(v)[None] for k, v in inputs.items()},
                                                  SYNTHETIC_BOUNDS)
    assert np.array_equal(expected["reason"].numpy(), prior["reason"])


def test_exits_that_leave_the_screen_are_off_screen():
    state = {"eye": [0.0, -2.2, 1.6], "target": [0.95, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.7, 0.6, 1.5)]}
    frame = _sphere_frame(state, resolution=48)
    batch = _batch([frame], 1, SYNTHETIC_BOUNDS)
    prior = numpy_analytic.analytic_refraction(generator_inputs(frame, 1, SYNTHETIC_BOUNDS), SYNTHETIC_BOUNDS)
    glass = batch["glass_mask"].numpy() > 0.5
    _, on_screen = project_to_ndc(batch["target_position"], batch["V"], batch["P"])
    traced = glass & (batch["target_valid"].numpy() > 0.5)
    leaves, stays = traced & ~on_screen.numpy(), traced & on_screen.numpy()
    assert leaves.sum() > 50 and stays.sum() > 50
    assert (prior["reason"][leaves] == REASON_OFF_SCREEN).mean() > 0.9
    assert (prior["reason"][stays] == REASON_OK).mean() > 0.9
    # 2 of its 432 glass pixels land on the floor at the image edge: torch float32 calls them
    # off-screen, numpy and torch float64 ok (measured)
    _compare(batch, SYNTHETIC_BOUNDS, label="ball lens at the edge", agreement=0.99)


def test_total_internal_reflection_is_marked_after_the_bounded_retries():
    bounds = SceneBounds((-8.0, -8.0, -7.0), (8.0, 8.0, 3.0))
    frame, trapped = _wedge_frame(2.5)
    inputs = generator_inputs(frame, 1, bounds)
    batch = _batch([frame], 1, bounds)
    assert trapped.sum() > 20
    for retries in (0, 1):
        options = AnalyticOptions(tir_retries=retries)
        prior = numpy_analytic.analytic_refraction(inputs, bounds, options)
        assert (prior["reason"][0, 0][trapped] == REASON_TIR).mean() > 0.9
        _compare(batch, bounds, options, label=f"wedge, IOR 2.5, {retries} retries")
    gentle = numpy_analytic.analytic_refraction(generator_inputs(_wedge_frame(1.2)[0], 1, bounds), bounds,
                                                AnalyticOptions(tir_retries=0))
    assert (gentle["reason"][0, 0][trapped] == REASON_TIR).mean() < 0.05


def test_intersecting_and_overlapping_glass_match_torch():
    """Paths through two glass objects: chained one behind the other, and interpenetrating."""
    for eye_z, second_radius in ((0.9, 0.45), (1.8, 0.6)):
        state = {"eye": [0.0, -5.0, eye_z], "target": [0.0, 0.0, 0.6],
                 "spheres": [(0.0, -0.5, 0.7, 0.45, 1.5), (0.1, 0.45, 0.7, second_radius, 1.33)]}
        batch = _batch([_sphere_frame(state, resolution=48)], 2, SYNTHETIC_BOUNDS)
        _compare(batch, SYNTHETIC_BOUNDS, label=f"two balls, eye z {eye_z}")


def test_degenerate_buffers_stay_finite_and_match_torch():
    """Zero normals and glass coinciding with the opaque surface (tests/test_analytic.py's case): no NaN,
    no numpy warning, the same reasons as torch."""
    from ssnrb.formats.frames import GLASS_INPUT_LAYOUT, layout_slice

    state = {"eye": [3.0, -3.5, 2.5], "target": [0.0, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.75, 0.62, 1.5)]}
    inputs = generator_inputs(_sphere_frame(state), 1, SYNTHETIC_BOUNDS)
    inputs["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "front.normal")] = 0.0
    inputs["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "back.position")] = \
        inputs["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "front.position")]
    with np.errstate(all="raise"):
        prior = numpy_analytic.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
        channels = numpy_analytic.prior_channels(inputs, SYNTHETIC_BOUNDS)
    assert np.isfinite(prior["position"]).all() and np.isfinite(channels).all()
    assert np.array_equal(prior["valid"], prior["reason"] == REASON_OK)
    expected = torch_analytic.analytic_refraction({k: torch.from_numpy(v)[None] for k, v in inputs.items()},
                                                  SYNTHETIC_BOUNDS)
    assert np.array_equal(expected["reason"].numpy(), prior["reason"])
