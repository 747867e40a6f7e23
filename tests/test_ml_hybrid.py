"""The hybrid method: world position + UV, the UV lookup where the screen lookup cannot see the point.

The occlusion / off-screen detector is checked on a hand-built frame with known answers;
the hybrid lookup with the ray-traced target as its prediction on the synthetic scene with
a constructed occluder; then training, inference and a checkpoint round trip of a small B.
"""

import math

import pytest
import torch

from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.ml.models.checkpoint import load_generator
from ssnrb.formats.frames import OPAQUE_CHANNELS, OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.refraction.fallback import camera_depth, screen_visibility
from ssnrb.ml.models.inference import predict_rbuffer, rbuffer_from_output
from ssnrb.ml.models.losses import generator_loss
from ssnrb.ml.data.refraction_frames import supervised_mask
from ssnrb.ml.eval.rbuffer_metrics import evaluate_split
from ssnrb.ml.models.generator import GeneratorConfig, RBufferGenerator, output_channels
from ssnrb.ml.refraction.projection import oracle, project_to_ndc
from ssnrb.formats.run_folder import read_log
from ssnrb.ml.train.train_generator import train

POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
COVERAGE = layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")
SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=2e-3, log_every=1, val_every=30, checkpoint_every=30,
                progress=False, warmup_steps=10)


def _wall_frame(size: int = 8, wall_distance: float = 2.0):
    """Camera at the origin looking down -Z, 90 degree fov (NDC = x / -z); a wall at z = -2 fills the
    image except the bottom-right pixel, which sees no surface. Returns (batch, bounds)."""
    bounds = SceneBounds((-10.0, -10.0, -10.0), (10.0, 10.0, 10.0))
    near, far = 0.1, 50.0
    projection = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0],
                               [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1.0, 0]])
    centres = (torch.arange(size) + 0.5) / size * 2 - 1
    x = centres[None, :].expand(size, size)
    y = -centres[:, None].expand(size, size)  # row 0 is the top
    wall = torch.stack([x * wall_distance, y * wall_distance, torch.full_like(x, -wall_distance)])
    opaque = torch.zeros(1, OPAQUE_CHANNELS, size, size)
    opaque[0, POSITION] = bounds.normalise(wall)
    opaque[0, COVERAGE] = 1.0
    opaque[0, COVERAGE, -1, -1] = 0.0
    opaque[0, POSITION, -1, -1] = 0.0
    return {"opaque": opaque, "V": torch.eye(4)[None], "P": projection[None]}, bounds


def _points(*points):
    return torch.tensor(points, dtype=torch.float32).T.reshape(1, 3, 1, len(points))


def test_the_detector_on_a_wall_with_known_answers():
    batch, bounds = _wall_frame()
    points = _points(
        (0.3, 0.2, -4.0),    # behind the wall: occluded
        (0.3, 0.2, -2.0),    # on the wall: visible
        (0.3, 0.2, -1.0),    # in front of the wall: visible
        (1.3 * 3.0, 0.0, -3.0),  # NDC x = 1.3: off-screen
        (0.0, 0.0, 3.0),     # behind the camera: off-screen
        (0.3, 0.2, -2.03),   # 1.5 % behind the wall: inside the 2 % tolerance, visible
        (0.875 * 2, -0.875 * 2, -2.0),  # on the uncovered bottom-right pixel's centre: background
    )
    visibility = screen_visibility(points, batch, bounds)
    flags = {name: visibility[name][0, 0, 0].tolist() for name in ("offscreen", "occluded", "background", "unusable")}
    assert flags["occluded"] == [True, False, False, False, False, False, False]
    assert flags["offscreen"] == [False, False, False, True, True, False, False]
    assert flags["background"] == [False, False, False, False, False, False, True]
    assert flags["unusable"] == [True, False, False, True, True, False, True]
    assert abs(float(visibility["ndc"][0, 0, 0, 3]) - 1.3) < 1e-5
    assert camera_depth(points, batch["V"])[0, 0, 0, :3].tolist() == pytest.approx([4.0, 2.0, 1.0])


def test_a_visible_point_next_to_a_nearer_object_is_not_flagged():
    """At a depth edge the point is tested against its own pixel's surface, not the nearer neighbour."""
    batch, bounds = _wall_frame(wall_distance=4.0)
    # a box 1 unit in front of the wall covers the left half of the image
    near_box = bounds.denormalise(batch["opaque"][:, POSITION]) * 0.75
    batch["opaque"][:, POSITION, :, :4] = bounds.normalise(near_box)[:, :, :, :4]
    # just right of the edge (between columns 3 and 4), on the wall
    on_wall = _points((0.05 * 4.0, 0.1 * 4.0, -4.0))
    behind_box = _points((-0.4 * 6.0, 0.1 * 6.0, -6.0))  # behind both box and wall
    assert not bool(screen_visibility(on_wall, batch, bounds)["unusable"].any())
    assert bool(screen_visibility(behind_box, batch, bounds)["occluded"].all())


def _true_output(batch: dict, bounds: SceneBounds, num_objects: int) -> torch.Tensor:
    """The raw hybrid head output that decodes to the ray-traced target exactly."""
    index = batch["target_object_index"].round().long().clamp(0, num_objects)
    logits = torch.nn.functional.one_hot(index[:, 0], num_objects + 1).permute(0, 3, 1, 2).float() * 20.0
    return torch.cat([bounds.normalise(batch["target_position"]), batch["target_uv"], logits], dim=1)


def _with_occluder(batch: dict, bounds: SceneBounds) -> tuple[dict, torch.Tensor]:
    """Paint a magenta opaque card halfway between camera and ground over the left half of the pixels the
    glass pixels' targets project to. Returns (batch, the card's pixel mask (B,1,H,W))."""
    batch = {k: v.clone() for k, v in batch.items()}
    height, width = batch["glass_mask"].shape[-2:]
    k = batch["screen"].shape[-1] // width
    card = torch.zeros_like(batch["glass_mask"], dtype=torch.bool)
    ground = bounds.denormalise(batch["opaque"][:, POSITION])
    camera = torch.linalg.inv(batch["V"])[:, :3, 3]
    ndc, _ = project_to_ndc(batch["target_position"], batch["V"], batch["P"])
    for sample in range(len(card)):
        supervised = supervised_mask(batch)[sample, 0]
        columns = ((ndc[sample, 0][supervised] + 1) * 0.5 * width).floor().long()
        rows = ((1 - ndc[sample, 1][supervised]) * 0.5 * height).floor().long()
        r0, r1 = int(rows.min()), int(rows.max()) + 1
        c0, c1 = int(columns.min()), int(columns.min() + columns.max() + 1) // 2
        card[sample, 0, r0:r1, c0:c1] = True
        halfway = camera[sample, :, None, None] + 0.5 * (ground[sample] - camera[sample, :, None, None])
        batch["opaque"][sample, POSITION] = torch.where(card[sample], bounds.normalise(halfway),
                                                        batch["opaque"][sample, POSITION])
        batch["screen"][sample, 0, r0 * k:r1 * k, c0 * k:c1 * k] = 1.0
        batch["screen"][sample, 1, r0 * k:r1 * k, c0 * k:c1 * k] = 0.0
        batch["screen"][sample, 2, r0 * k:r1 * k, c0 * k:c1 * k] = 1.0
    return batch, card


def test_with_the_true_target_the_hybrid_fixes_occluded_and_offscreen_pixels(synthetic_dataset):
    """Measured: 553 of 1161 supervised pixels have their target hidden (by the card, a few off-screen);
    98.9 % of them fall back, with L1 0.0034 against the traced albedo where the screen oracle has 0.64;
    no visible target falls back."""
    frames = RefractionFrames(synthetic_dataset, "train")
    batch, _ = _with_occluder(frames.batch(range(8)), frames.bounds)
    textures = frames.object_textures()
    result = rbuffer_from_output("hybrid", _true_output(batch, frames.bounds, frames.num_objects), batch,
                                 frames.bounds, textures)
    screen_oracle = oracle(batch["screen"], batch["target_position"], batch["V"], batch["P"])[0]
    hybrid_error = (result["rbuffer_texture"] - batch["target_albedo"]).abs().mean(dim=1, keepdim=True)
    oracle_error = (screen_oracle - batch["target_albedo"]).abs().mean(dim=1, keepdim=True)
    mask = supervised_mask(batch)
    # the pixels the screen oracle gets wrong by construction: their target is behind the card or off-screen
    unseen = mask & (oracle_error > 0.2)
    assert int(unseen.sum()) >= 30, int(unseen.sum())
    assert float(result["fallback"][unseen].float().mean()) >= 0.9
    hybrid_unseen, oracle_unseen = float(hybrid_error[unseen].mean()), float(oracle_error[unseen].mean())
    assert hybrid_unseen <= 0.1 * oracle_unseen and hybrid_unseen < 0.05, (hybrid_unseen, oracle_unseen)
    # and where the screen lookup can see the target, the hybrid keeps it (almost nowhere falls back)
    seen = mask & ~unseen
    assert float(result["fallback"][seen].float().mean()) < 0.05
    assert float(hybrid_error[mask].mean()) <= float(oracle_error[mask].mean())
    # the hybrid's own reference scores the true target 0
    assert evaluate_split("hybrid_oracle", frames)["r_l1"] == 0.0


def test_the_hybrid_loss_is_zero_at_the_target_and_uses_the_larger_world_weight(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch([0, 1])
    exact = _true_output(batch, frames.bounds, frames.num_objects)
    _, parts = generator_loss("hybrid", exact, batch, frames.bounds, tv_weight=0.0)
    assert parts["world_l1"] < 1e-6 and parts["ndc_l1"] < 1e-4 and parts["uv_l1"] < 1e-6
    assert parts["cross_entropy"] < 1e-6
    shifted = exact.clone()
    shifted[:, 2] += 0.1  # 0.1 normalised units of world error, nothing else
    loss_default, _ = generator_loss("hybrid", shifted, batch, frames.bounds, tv_weight=0.0, ndc_weight=0.0)
    loss_ssnrb_weight, _ = generator_loss("hybrid", shifted, batch, frames.bounds, tv_weight=0.0, ndc_weight=0.0,
                                          world_weight=0.1)
    assert float(loss_default) == pytest.approx(5 * float(loss_ssnrb_weight), rel=1e-4)


@pytest.fixture(scope="module")
def hybrid_run(synthetic_dataset, tmp_path_factory, one_torch_thread):
    run_dir = tmp_path_factory.mktemp("runs") / "hybrid"
    summary = train(synthetic_dataset, method="hybrid", steps=60, out_dir=run_dir, base="opaque", **SETTINGS)
    return run_dir, summary


def test_a_short_training_lowers_the_loss_and_reports_the_fallback(hybrid_run):
    """Measured (1 thread): 60 steps of hybrid/xs take ~3 s (~15 s on the loaded 2-core machine); the loss
    falls ~3.9x (3.90 -> 1.01)."""
    run_dir, summary = hybrid_run
    losses = {e["step"]: e["loss"] for e in read_log(run_dir) if e["split"] == "train"}
    first = sum(losses[s] for s in range(1, 6)) / 5
    last = sum(losses[s] for s in range(56, 61)) / 5
    assert last < 0.5 * first, (first, last)
    val = summary["val"]
    for key in ("r_l1", "albedo_l1", "fallback_fraction", "coordinate_error", "uv_error", "index_accuracy"):
        assert val[key] is not None and math.isfinite(val[key]), key
    assert 0.0 <= val["fallback_fraction"] <= 1.0


def test_a_hybrid_checkpoint_round_trips(hybrid_run, synthetic_dataset):
    run_dir, _ = hybrid_run
    model = load_generator(run_dir)
    assert model.config.method == "hybrid" and model.config.base == "opaque"
    frames = RefractionFrames(synthetic_dataset, "test")
    result = predict_rbuffer(run_dir, frames[0], frames.object_textures())
    again = predict_rbuffer(model, frames[0], frames.object_textures())
    assert tuple(result["coordinates"].shape) == (3, 32, 32) and tuple(result["uv"].shape) == (2, 32, 32)
    assert result["fallback"].dtype == torch.bool and tuple(result["fallback"].shape) == (1, 32, 32)
    glass = frames[0]["glass_mask"] > 0.5
    assert bool((result["fallback"] <= glass).all())
    assert torch.equal(result["rbuffer_texture"], again["rbuffer_texture"])
    # a fresh model of the same config with these weights computes the same head output
    fresh = RBufferGenerator(GeneratorConfig(**model.config.as_dict()))
    fresh.load_state_dict(model.state_dict())
    batch = frames.batch([0])
    with torch.no_grad():
        assert torch.equal(fresh.eval()(batch["opaque"], batch["glass"]), model.eval()(batch["opaque"], batch["glass"]))
    assert output_channels("hybrid", frames.num_objects) == 3 + 2 + frames.num_objects + 1
