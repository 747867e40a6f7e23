"""W2S projection and lookup against the analytic scene; the oracle and identity references.

Measured on the synthetic scene (32x32, k = 4, smooth texture, half-float screen texture):
round trip within 4e-6 px; lookup vs albedo pass mean 0.0021, max 0.013 (a half-texel
shift gives 0.018, align_corners=True 0.010, flipped rows 0.30); against the ray-traced
refracted albedo the oracle scores 0.0020 and identity 0.216.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.formats import contract
from ssnrb.formats.camera import project_points
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.formats.frames import load_frame
from ssnrb.ml.data.refraction_frames import supervised_mask
from ssnrb.ml.eval.rbuffer_metrics import MaskedMean, evaluate_split, mean_abs, rbuffer_metrics
from ssnrb.ml.refraction.references import reference_result
from ssnrb.ml.refraction.projection import lookup, pixel_centre_ndc, project_to_ndc, uv_lookup


def _opaque_world_and_albedo(dataset, frames):
    raw = [load_frame(dataset, i, frames.manifest) for i in frames.frame_indices]
    position = torch.stack([torch.from_numpy(np.stack([f[f"opaque.position.{c}"] for c in contract.XYZ])) for f in raw])
    albedo = torch.stack([torch.from_numpy(np.stack([f[f"opaque.albedo.{c}"] for c in contract.RGB])) for f in raw])
    return position, albedo


def test_opaque_positions_project_onto_pixel_centres(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch(range(len(frames)))
    position, _ = _opaque_world_and_albedo(synthetic_dataset, frames)
    covered = batch["opaque"][:, 10:11] > 0.5
    ndc, in_frustum = project_to_ndc(position, batch["V"], batch["P"])
    assert bool(in_frustum[covered].all())
    error_px = (ndc - pixel_centre_ndc(len(frames), 32, 32)).abs() * 16  # NDC span 2 = 32 px
    assert float(error_px[covered.expand(-1, 2, -1, -1)].max()) < 1e-4
    # the numpy convention module agrees with the torch projection
    numpy_ndc, _ = project_points(batch["V"][0].double().numpy(), batch["P"][0].double().numpy(),
                                  position[0].permute(1, 2, 0).double().numpy())
    np.testing.assert_allclose(numpy_ndc.transpose(2, 0, 1), ndc[0].numpy(), atol=1e-5)


def test_lookup_of_the_screen_texture_reproduces_the_albedo_pass(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch(range(len(frames)))
    position, albedo = _opaque_world_and_albedo(synthetic_dataset, frames)
    covered = batch["opaque"][:, 10:11]
    interior = -F.max_pool2d(-covered, 3, 1, 1) > 0.5  # away from the ground's edge
    ndc, _ = project_to_ndc(position, batch["V"], batch["P"])

    def error(texture, grid_ndc=ndc):
        return mean_abs(lookup(texture, grid_ndc), albedo)[interior]

    correct = error(batch["screen"])
    assert float(correct.mean()) < 0.005 and float(correct.max()) < 0.03
    # the bound separates the conventions that are easy to get wrong
    assert float(error(batch["screen"].flip(-2)).mean()) > 0.1
    half_texel = torch.tensor([1.0 / 128, 0.0]).view(1, 2, 1, 1)
    assert float(error(batch["screen"], ndc + half_texel).mean()) > 0.01
    corners = F.grid_sample(batch["screen"], torch.stack([ndc[:, 0], -ndc[:, 1]], -1), align_corners=True,
                            padding_mode="border")
    assert float(mean_abs(corners, albedo)[interior].mean()) > 0.007


def test_points_behind_the_camera_are_flagged_and_finite():
    view = torch.eye(4)[None]
    projection = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, -1.02, -0.202], [0, 0, -1.0, 0]])[None]
    points = torch.tensor([[0.1, 0.2, -2.0],    # in front, on screen
                           [0.0, 0.0, 0.0],     # the camera centre: w = 0
                           [0.3, -0.4, 1e-7],   # just behind
                           [5.0, 3.0, 2.0],     # behind
                           [9.0, 0.0, -1.0]])   # in front, off-screen
    points = points.T.reshape(1, 3, 5, 1).clone().requires_grad_(True)
    ndc, in_frustum = project_to_ndc(points, view, projection)
    assert in_frustum.flatten().tolist() == [True, False, False, False, False]
    assert bool(torch.isfinite(ndc).all())
    texture = torch.rand(1, 3, 8, 8)
    (lookup(texture, ndc).sum() + ndc.sum()).backward()
    assert bool(torch.isfinite(points.grad).all())


def test_oracle_is_near_exact_and_identity_clearly_worse(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    oracle = evaluate_split("oracle", frames)
    identity = evaluate_split("identity", frames)
    assert oracle["r_l1"] == 0.0  # the paper's R.L1 takes the oracle lookup as its reference
    assert oracle["albedo_l1"] < 0.005
    assert identity["albedo_l1"] > 0.1 and identity["albedo_l1"] > 20 * oracle["albedo_l1"]
    assert identity["r_l1"] > 0.1


def test_r_l1_on_a_hand_worked_two_by_two_frame():
    """A 2x2 frame whose targets sit on known texels: R.L1 of the oracle and identity worked out by hand.

    Camera at the origin looking down -Z with a 90 degree field of view, so a point (x, y, -2)
    has NDC (x, y) / 2; the 2x2 screen texture's texel centres are NDC (+-0.5, +-0.5), row 0 on
    top. Texels: top 0.1 0.3, bottom 0.5 0.9 (all channels). Targets: pixel (0,0) -> texel
    (1,1) = 0.9; (0,1) -> texel (1,0) = 0.5; (1,0) -> halfway between the top texels = 0.2;
    (1,1) is not glass. Identity reads each pixel's own texel (0.1, 0.3, 0.5), so its R.L1 is
    (|0.1 - 0.9| + |0.3 - 0.5| + |0.5 - 0.2|) / 3 = 1.3 / 3; the oracle reads the targets: 0.
    """
    view = torch.eye(4)[None]
    projection = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, -1.02, -0.202], [0, 0, -1.0, 0]])[None]
    targets = torch.tensor([[[1.0, -1.0, -2.0], [-1.0, -1.0, -2.0]],
                            [[0.0, 1.0, -2.0], [-1.0, 1.0, -2.0]]]).permute(2, 0, 1)[None]
    texels = torch.tensor([[0.1, 0.3], [0.5, 0.9]], dtype=torch.float64)
    batch = {"target_position": targets.double(), "V": view.double(), "P": projection.double(),
             "screen": texels.expand(1, 3, 2, 2), "glass_mask": torch.tensor([[1.0, 1], [1, 0]])[None, None],
             "target_valid": torch.ones(1, 1, 2, 2), "target_albedo": torch.zeros(1, 3, 2, 2)}
    scores = {}
    for name in ("oracle", "identity"):
        accumulators = {}
        rbuffer_metrics(name, reference_result(name, batch), batch, accumulators)
        scores[name] = accumulators["r_l1"].value()
    assert scores["oracle"] == pytest.approx(0.0, abs=1e-12)
    assert scores["identity"] == pytest.approx(1.3 / 3, abs=1e-12)


def test_uv_lookup_of_the_ground_truth_reproduces_the_refracted_albedo(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch(range(len(frames)))
    texture = uv_lookup(frames.object_textures(), batch["target_uv"], batch["target_object_index"])
    error = MaskedMean()
    error.add(mean_abs(texture, batch["target_albedo"]), supervised_mask(batch))
    assert error.value() < 0.002
    background = uv_lookup(frames.object_textures(), batch["target_uv"], torch.zeros_like(batch["target_uv"][:, :1]))
    assert float(background.abs().max()) == 0.0
