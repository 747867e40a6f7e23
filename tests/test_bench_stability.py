"""bench stability: strata masks, per-case scoring, NaN/crash accounting, flicker, and the case scenes."""

import json
import math

import pytest
import torch
from synthetic_dataset import write_synthetic_dataset

from ssnrb.bench import stability
from ssnrb.formats import contract
from ssnrb.ml.refraction import strata
from ssnrb.formats.frames import OPAQUE_INPUT_LAYOUT, layout_slice
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.data.refraction_frames import supervised_mask
from ssnrb.ml.models.generator import GeneratorConfig, RBufferGenerator


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    folder = tmp_path_factory.mktemp("stability") / "data"
    write_synthetic_dataset(folder, frames=20, resolution=24, beauty=False)
    return folder


@pytest.fixture(scope="module")
def test_frames(synthetic):
    return RefractionFrames(synthetic, "test", cache=False)


def _opaque_positions(batch, bounds):
    return bounds.denormalise(batch["opaque"][:, layout_slice(OPAQUE_INPUT_LAYOUT, "position")])


def _off_screen_by_the_camera(points, view, fov, aspect):
    """Points (B,3,H,W) -> (off-screen, behind the camera: (B,1,H,W) bool, margin: float), from the camera's
    pose (eye and right/up/backward axes: the columns of V^-1) and its angles alone, in float64. The margin is
    the smallest distance of a point from the frustum's boundary: from the camera plane in scene units, from
    the frame's edges in NDC units (x / (-z tan(fov/2) aspect), y / (-z tan(fov/2)), as the hand-worked test)."""
    to_world = torch.linalg.inv(view.double())
    eye, axes = to_world[:, :3, 3], to_world[:, :3, :3]
    offset = points.double() - eye[:, :, None, None]
    x, y, z = (torch.einsum("bj,bjhw->bhw", axes[:, :, i], offset)[:, None] for i in range(3))
    depth = -z  # the camera looks down its -z axis
    behind = depth <= 0
    u, v = (x / (depth * math.tan(fov / 2) * aspect)).abs(), (y / (depth * math.tan(fov / 2))).abs()
    edge = torch.minimum((u - 1).abs(), (v - 1).abs())[~behind]
    margin = min(float(depth.abs().min()), float(edge.min()) if edge.numel() else math.inf)
    return behind | (u > 1) | (v > 1), behind, margin


def test_offscreen_mask_is_the_supervised_targets_outside_the_view(synthetic, test_frames):
    """Expected from each frame's camera (pose from V, field of view from frame.json), not from P or the code's
    projection: the real targets (all on screen in this scene), then targets scattered around the camera."""
    batch = test_frames.batch(range(len(test_frames)))
    cameras = [json.loads((contract.frame_dir(synthetic, int(index)) / contract.FRAME_META_FILE).read_text())
               ["camera"] for index in batch["frame_index"]]
    assert {(c["type"], c["fov"], c["aspect"]) for c in cameras} == {("PERSP", cameras[0]["fov"], 1.0)}
    fov, aspect = cameras[0]["fov"], cameras[0]["aspect"]
    supervised = (batch["glass_mask"] > 0.5) & (batch["target_valid"] > 0.5)
    assert int(supervised.sum()) > 50
    off, _, margin = _off_screen_by_the_camera(batch["target_position"], batch["V"], fov, aspect)
    assert margin > 1e-4  # no point within float32 reach of the boundary: both sides classify every point alike
    assert torch.equal(strata.offscreen_mask(batch), supervised & off)
    # targets scattered along and across their view rays: -1 .. 2 times as far from the eye, +-1.5 units aside
    generator = torch.Generator().manual_seed(0)
    targets = batch["target_position"]
    eye = torch.linalg.inv(batch["V"].double())[:, :3, 3].float()[:, :, None, None]
    along = 3.0 * torch.rand((targets.shape[0], 1) + targets.shape[2:], generator=generator) - 1.0
    scattered = eye + along * (targets - eye) + 3.0 * (torch.rand(targets.shape, generator=generator) - 0.5)
    off, behind, margin = _off_screen_by_the_camera(scattered, batch["V"], fov, aspect)
    assert margin > 1e-4
    expected = supervised & off
    # every kind among the supervised targets (72 on screen, 25 beside the view, 50 behind the camera)
    assert int((supervised & ~off).sum()) > 10 and int((expected & ~behind).sum()) > 10
    assert int((supervised & behind).sum()) > 10
    assert torch.equal(strata.offscreen_mask(dict(batch, target_position=scattered)), expected)
    # move every target far to the camera's right: all supervised pixels go off-screen
    right = torch.linalg.inv(batch["V"].double())[:, :3, 0].float()  # camera x axis in world space
    moved = dict(batch, target_position=batch["target_position"] + 100.0 * right[:, :, None, None])
    assert torch.equal(strata.offscreen_mask(moved), supervised)


def test_offscreen_mask_on_a_hand_worked_camera():
    """Camera at the origin looking down -Z, 90 degree field of view: NDC = (x, y) / -z, worked out per pixel."""
    view = torch.eye(4)[None]
    projection = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, -1.02, -0.202], [0, 0, -1.0, 0]])[None]
    targets = torch.tensor([[[0.5, 0.5, -2.0],    # NDC (0.25, 0.25): on screen
                             [3.0, 0.0, -2.0],    # NDC (1.5, 0): right of the view
                             [0.0, -2.0, -2.0]],  # NDC (0, -1): on the bottom edge, still on screen
                            [[0.0, 0.0, 2.0],     # behind the camera
                             [3.0, 0.0, -2.0],    # off-screen, but not a glass pixel
                             [0.0, 5.0, -2.0]]])  # off-screen, but no valid target
    batch = {"target_position": targets.permute(2, 0, 1)[None], "V": view, "P": projection,
             "glass_mask": torch.tensor([[1.0, 1, 1], [1, 0, 1]])[None, None],
             "target_valid": torch.tensor([[1.0, 1, 1], [1, 1, 0]])[None, None]}
    expected = torch.tensor([[False, True, False], [True, False, False]])[None, None]
    assert torch.equal(strata.offscreen_mask(batch), expected)


def test_occluded_mask_known_answers(test_frames):
    """Target = the opaque point at its own pixel: visible; pushed 50 % farther along the same camera ray: hidden."""
    batch = test_frames.batch(range(len(test_frames)))
    bounds = test_frames.bounds
    opaque = _opaque_positions(batch, bounds)
    covered = batch["opaque"][:, layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")] > 0.5
    glass = batch["glass_mask"] > 0.5
    at_surface = dict(batch, target_position=opaque, target_valid=covered.float())
    assert int(strata.occluded_mask(at_surface, bounds).sum()) == 0
    eye = torch.linalg.inv(batch["V"].double())[:, :3, 3].float()[:, :, None, None]
    behind = dict(at_surface, target_position=eye + 1.5 * (opaque - eye))
    hidden = strata.occluded_mask(behind, bounds)
    candidates = glass & covered
    assert int(candidates.sum()) > 50
    # the same ray hits the same pixel, so every covered glass pixel is hidden (50 % >> the 2 % tolerance)
    assert torch.equal(hidden, candidates)
    # 1 % farther is inside the tolerance: not hidden
    barely = dict(at_surface, target_position=eye + 1.01 * (opaque - eye))
    assert int(strata.occluded_mask(barely, bounds).sum()) == 0


def test_score_references_and_strata(test_frames):
    oracle = stability.score("oracle", [test_frames])
    identity = stability.score("identity", [test_frames])
    assert oracle["finite"] and identity["finite"]
    assert oracle["r_l1"] == pytest.approx(0.0, abs=1e-6)
    assert identity["r_l1"] > 0.02  # the spheres bend the view: ignoring refraction is wrong
    assert set(oracle["strata"]) == {"offscreen", "occluded", "invalid"}
    for name in ("offscreen", "occluded", "invalid"):
        assert 0.0 <= oracle["strata"][name]["fraction"] <= 1.0
    assert oracle["strata"]["invalid"]["finite"] is True


def test_nan_model_is_reported_not_finite_and_crashes_are_recorded(test_frames):
    torch.manual_seed(0)
    model = RBufferGenerator(GeneratorConfig.for_size("ssnrb", "xs", num_objects=test_frames.num_objects,
                                                      bounds=test_frames.manifest["bounds"]))
    healthy = stability.score(model, [test_frames])
    assert healthy["finite"] is True and math.isfinite(healthy["r_l1"])
    with torch.no_grad():
        model.head[-1].bias.fill_(float("nan"))
    broken = stability.score(model, [test_frames])
    assert broken["finite"] is False

    def explode():
        raise RuntimeError("boom at step 3")

    recorded = stability.guarded(explode)
    assert recorded["finite"] is False and "boom at step 3" in recorded["crashed"]
    table = stability.score_methods({"ssnrb": "crashed: SsnrbError: training diverged"}, [test_frames])
    assert table["ssnrb"] == {"finite": False, "crashed": "SsnrbError: training diverged"}
    assert table["oracle"]["finite"] is True and table["oracle"]["crashed"] is None


def test_flicker_of_the_oracle_is_zero_against_its_own_reference(synthetic):
    frames = [RefractionFrames(synthetic, split, cache=False) for split in ("train", "val", "test")]
    oracle = stability.flicker_of("oracle", frames)
    identity = stability.flicker_of("identity", frames)
    assert oracle["finite"] and oracle["pairs"] == 19
    assert oracle["own_reference"]["flicker"] == pytest.approx(0.0, abs=1e-6)
    assert identity["own_reference"]["flicker"] > 0.01  # refraction ignored: its error moves with the camera


def test_flicker_on_known_sequences():
    mask = torch.ones(1, 4, 4, dtype=torch.bool)
    truths = [torch.full((3, 4, 4), 0.1 * t) for t in range(5)]
    steady = stability.flicker((truth + 0.2, truth, mask) for truth in truths)
    assert steady["flicker"] == pytest.approx(0.0, abs=1e-7)  # a constant error does not flicker
    assert steady["error_change"] == pytest.approx(0.0, abs=1e-7) and steady["pairs"] == 4
    alternating = stability.flicker((truth + (0.05 if t % 2 else -0.05), truth, mask)
                                    for t, truth in enumerate(truths))
    assert alternating["flicker"] == pytest.approx(0.1, abs=1e-6)  # |+-0.05 - -+0.05| every pair
    assert alternating["error_change"] == pytest.approx(0.0, abs=1e-7)  # same |error| each frame
    growing = stability.flicker((truth * 0 + 0.01 * t, truth * 0, mask) for t, truth in enumerate(truths))
    assert growing["error_change"] == pytest.approx(0.01, abs=1e-7)
    # pixels outside either frame's mask do not count
    half = mask.clone()
    half[:, :, 2:] = False
    masked = stability.flicker([(torch.zeros(3, 4, 4), torch.zeros(3, 4, 4), mask),
                                (torch.cat([torch.zeros(3, 4, 2), torch.ones(3, 4, 2)], dim=2),
                                 torch.zeros(3, 4, 4), half)])
    assert masked["flicker"] == pytest.approx(0.0, abs=1e-7)


def test_layers_scene_exports_one_frame_with_its_panes(tmp_path):
    from ssnrb.ssnrb_addon.scenes.failure_cases import build_case_scene
    from ssnrb.cli import main

    blend = tmp_path / "layers3.blend"
    build_case_scene("layers3", blend)
    assert main(["export", str(blend), "--out", str(tmp_path / "data"), "--frames", "1", "--res", "16",
                 "--no-beauty"]) == 0
    manifest = contract.read_manifest(tmp_path / "data")
    assert [g["name"] for g in manifest["glass"]] == ["Pane0", "Pane1", "Pane2"]
    assert contract.done_frames(manifest) == [0]


def test_offscreen_scene_sends_most_targets_off_screen(tmp_path):
    from ssnrb.ssnrb_addon.scenes.failure_cases import offscreen_scene
    from ssnrb.cli import main
    from ssnrb import ensure_registered

    ensure_registered()
    blend = tmp_path / "offscreen.blend"
    offscreen_scene(blend)
    assert main(["export", str(blend), "--out", str(tmp_path / "data"), "--frames", "2", "--res", "24",
                 "--no-beauty"]) == 0
    frames = RefractionFrames(tmp_path / "data", "train", cache=False)
    batch = frames.batch(range(len(frames)))
    supervised = float(supervised_mask(batch).sum())
    assert supervised > 20
    # the prism bends ~29 degrees outward at the frame edge. This export (24², 2 frames) at --seed 0-7: 0.915,
    # 0.944, 0.937, 0.886, 0.919, 0.942, 0.953, 0.890 (mean 0.923, sd 0.025, mean - 3 sd 0.85; no --seed is 0's);
    # broken scenes: the prism mirrored (pi - its rotation, as the occluded scene's: bends into the frame)
    # 0.62 / 0.44 / 0.56 at seeds 0-2, the prism at IOR 1.01 (no bend) 0.0
    fraction = float(strata.offscreen_mask(batch).sum()) / supervised
    print(f"off-screen fraction {fraction:.3f}")
    assert fraction > 0.8
