"""B on the analytic base: with a zero offset it is the prior exactly; it trains, resumes, predicts and exports."""

import pytest
import torch

from random_head import save_random_head
from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.errors import SsnrbError
from ssnrb.formats import run_folder
from ssnrb.ml.data.crops import crop_batch
from ssnrb.ml.data.refraction_frames import RefractionFrames, supervised_mask
from ssnrb.ml.eval.rbuffer_metrics import evaluate_split
from ssnrb.ml.models.build import build_generator
from ssnrb.ml.models.checkpoint import load_generator, read_checkpoint_config
from ssnrb.ml.models.generator import GeneratorConfig
from ssnrb.ml.models.inference import generator_output, predict_rbuffer
from ssnrb.ml.refraction.prior import PRIOR_CHANNELS, FramesWithPrior, prior_channels
from ssnrb.ml.refraction.references import reference_result
from ssnrb.ml.train.train_generator import train

SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=2e-3, val_every=10, checkpoint_every=10, progress=False)


@pytest.fixture(scope="module")
def frames(synthetic_dataset):
    return RefractionFrames(synthetic_dataset, "test")


def _zero_offset_model(method, frames):
    config = GeneratorConfig.for_size(method, "xs", num_objects=frames.num_objects, bounds=frames.manifest["bounds"],
                                      base="analytic")
    return build_generator(config).eval()  # a fresh B on the analytic base starts at the prior (zero offset)


@pytest.mark.parametrize("method", ["ssnrb", "screen"])
def test_a_fresh_b_returns_the_analytic_prior(frames, method, one_torch_thread):
    batch = frames.batch([0, 1])
    model = _zero_offset_model(method, frames)
    predicted = predict_rbuffer(model, batch)
    prior = reference_result("analytic", batch, frames.bounds)
    where = prior["valid"].expand_as(prior["rbuffer_texture"])
    assert int(prior["valid"].sum()) > 50  # the synthetic glass refracts onto the floor and wall
    difference = (predicted["rbuffer_texture"] - prior["rbuffer_texture"]).abs()[where]
    assert float(difference.max()) < 1e-4
    # where the prior failed, the base is refraction ignored: the glass pixel's own opaque point
    failed = (batch["glass_mask"] > 0.5) & ~prior["valid"]
    if method == "ssnrb" and failed.any():
        opaque = frames.bounds.denormalise(batch["opaque"][:, :3])
        assert torch.allclose(predicted["coordinates"][failed.expand(-1, 3, -1, -1)],
                              opaque[failed.expand(-1, 3, -1, -1)], atol=1e-4)


def test_the_prior_is_required_and_cached_per_frame(synthetic_dataset, one_torch_thread):
    frames = RefractionFrames(synthetic_dataset, "train")
    model = _zero_offset_model("ssnrb", frames)
    batch = frames.batch([2])
    with pytest.raises(SsnrbError, match="analytic prior"):
        model(batch["opaque"], batch["glass"])
    cached = FramesWithPrior(frames)
    first = cached.batch([2, 3])["prior"]
    assert first.shape == (2, PRIOR_CHANNELS) + tuple(batch["opaque"].shape[-2:])
    assert torch.equal(first[0], prior_channels(batch, frames.bounds)[0])  # a frame's prior is its own
    assert torch.equal(cached.batch([3, 2])["prior"][1], first[0])
    # crops cut the prior with every other pixel array, so it stays aligned with the inputs
    cropped = crop_batch(cached.batch([2]), 8, seed=0, step=0)
    assert cropped["prior"].shape[-2:] == cropped["opaque"].shape[-2:] == (8, 8)
    assert torch.equal(generator_output(model, cropped), model(cropped["opaque"], cropped["glass"], cropped["prior"]))


@pytest.mark.parametrize("method", ["ssnrb", "screen"])
def test_training_on_the_analytic_base_learns_and_resumes(synthetic_dataset, tmp_path, method, one_torch_thread):
    """10 steps, stop, resume to 20 = 20 steps straight (weights to 1e-6); val R.L1 stays at its prior's.

    "Learns" is weak at this budget: B starts at its prior exactly (zero offset) and 20 steps do not beat
    it on val. Measured val R.L1 / the zero-offset B's at seeds 0-2: ssnrb 1.0042, 1.0040, 1.0074; screen
    1.0046, 1.0001, 1.0062 (100 steps: 0.9999-1.0010), so the bound, 1.02, holds the run to its prior within
    that spread. Broken variants: the training loss negated (gradient ascent) ends at 12.2 (ssnrb) / 10.7
    (screen) x the prior; a resume that drops the saved AdamW moments differs from the straight run by 8e-4.
    """
    run, straight = tmp_path / method, tmp_path / f"{method}_straight"
    first = train(synthetic_dataset, method=method, steps=10, out_dir=run, base="analytic", **SETTINGS)
    config = read_checkpoint_config(first["checkpoint"])
    assert config["model"]["base"] == "analytic"
    at_10 = load_generator(run)
    resumed = train(synthetic_dataset, method=method, steps=20, out_dir=run, resume=True, **SETTINGS)
    assert resumed["step"] == 20 and resumed["val"]["r_l1"] is not None
    uninterrupted = train(synthetic_dataset, method=method, steps=20, out_dir=straight, base="analytic", **SETTINGS)
    model, reference = load_generator(run), load_generator(straight)
    # the resumed curve is the uninterrupted one (measured: equal to the bit); the second half moved the weights
    for (name, weight), other in zip(model.state_dict().items(), reference.state_dict().values()):
        assert float((weight - other).abs().max()) <= 1e-6, name
    assert max(float((w - b).abs().max()) for w, b in zip(model.state_dict().values(),
                                                         at_10.state_dict().values())) > 1e-4
    assert resumed["val"]["r_l1"] == pytest.approx(uninterrupted["val"]["r_l1"], abs=1e-6)
    # the prior, weight-free: a fresh B on the analytic base (zero offset) scored on the same val frames
    val = RefractionFrames(synthetic_dataset, "val")
    prior = evaluate_split(_zero_offset_model(method, val), FramesWithPrior(val))["r_l1"]
    print(f"{method}: val R.L1 {resumed['val']['r_l1']:.6f}, prior {prior:.6f} "
          f"({resumed['val']['r_l1'] / prior:.4f})")
    assert resumed["val"]["r_l1"] <= 1.02 * prior  # seeds: at most 1.0074; gradient ascent: 10.7-12.2
    frames = RefractionFrames(synthetic_dataset, "test")
    batch = frames.batch([0])
    result = predict_rbuffer(model, batch)
    assert torch.isfinite(result["rbuffer_texture"]).all()
    supervised = supervised_mask(batch)
    assert float(result["valid"][supervised].float().mean()) > 0.8


def test_a_b_that_does_not_leave_the_prior_stops_at_the_stall_step(synthetic_dataset, tmp_path, one_torch_thread):
    """The gate's stall rule (ml/train/gate.stall_rule, train's default with the gate on): a B that cannot move
    (learning rate 1e-9) is no better than the prior at its first validation from step 40 on, so the run ends
    there with a checkpoint and says why; without the rule it spends its 80 steps."""
    from ssnrb.formats.run_folder import read_log
    from ssnrb.ml.train.gate import stall_rule

    settings = {**SETTINGS, "lr": 1e-9, "val_every": 20, "checkpoint_every": 20}
    stalled = train(synthetic_dataset, method="ssnrb", steps=80, out_dir=tmp_path / "stalled", base="analytic",
                    stop_when=stall_rule(synthetic_dataset, 40, "cpu"), **settings)
    assert stalled["step"] == 40 and "no better than the prior" in stalled["stopped"]
    assert stalled["checkpoint"].endswith("step_0000040.json")
    assert [e["step"] for e in read_log(tmp_path / "stalled") if e["split"] == "stop"] == [40]
    full = train(synthetic_dataset, method="ssnrb", steps=80, out_dir=tmp_path / "full", base="analytic", **settings)
    assert full["step"] == 80 and full["stopped"] is None


def test_the_stall_rule_stops_only_a_b_no_better_than_the_prior(synthetic_dataset, one_torch_thread):
    """stall_rule against the prior's own val score: before the stall step never; from it on, a B within the gate's
    tie tolerance of the prior (or worse) stops, a better one goes on."""
    from ssnrb.ml.train.gate import TIE_TOLERANCE, stall_rule

    val = FramesWithPrior(RefractionFrames(synthetic_dataset, "val"))
    prior = evaluate_split(_zero_offset_model("ssnrb", val), val)["albedo_l1"]
    stop_when = stall_rule(synthetic_dataset, 40, "cpu")
    assert stop_when(20, {"albedo_l1": prior}) is None
    assert "no better than the prior" in stop_when(40, {"albedo_l1": prior})
    assert stop_when(60, {"albedo_l1": prior * 1.2}) is not None
    assert stop_when(60, {"albedo_l1": prior * (1 - 2 * TIE_TOLERANCE)}) is None
    assert stop_when(60, {"albedo_l1": None}) is None


def test_a_head_without_such_a_base_is_refused(synthetic_dataset, tmp_path):
    with pytest.raises(SsnrbError, match="no 'opaque' base"):
        train(synthetic_dataset, method="uv", steps=1, out_dir=tmp_path / "uv", base="opaque", **SETTINGS)


def test_the_onnx_b_on_the_numpy_prior_equals_the_torch_pipeline(synthetic_dataset, tmp_path, one_torch_thread):
    """What the Blender preview runs (ONNX B fed the numpy arrays' prior, numpy projection and lookup)
    against the torch pipeline (ml/models/inference.predict_rbuffer, torch prior) on the same frames."""
    pytest.importorskip("onnxruntime")
    import numpy as np

    from ssnrb.formats import contract
    from ssnrb.formats.frames import generator_inputs, load_frame
    from ssnrb.ml.deploy.onnx import export_onnx
    from ssnrb.ssnrb_addon import onnx_inference

    run = tmp_path / "run"
    train(synthetic_dataset, method="ssnrb", steps=2, out_dir=run, base="analytic", **SETTINGS)
    # after 2 steps B still outputs about its prior, which a graph that lost the head would match too:
    # randomise the head (the offset's conv included) and save it as the run's latest checkpoint
    save_random_head(run)
    path = export_onnx(run)
    assert path == run_folder.onnx_path(run, "generator")
    network = onnx_inference.open_run_generator(run, threads=1)
    assert list(network.inputs) == ["opaque", "glass", "prior"] and onnx_inference.needs_prior(network)
    model = load_generator(run)
    manifest = contract.read_manifest(synthetic_dataset)
    frames = RefractionFrames(synthetic_dataset, "test")
    for position, index in enumerate(frames.frame_indices):
        inputs = generator_inputs(load_frame(synthetic_dataset, index, manifest), len(manifest["glass"]),
                                  network.bounds)
        got = onnx_inference.predict_rbuffer(network, inputs)
        expected = predict_rbuffer(model, frames[position])
        torch_prior = prior_channels({k: v[None] for k, v in frames[position].items()
                                      if isinstance(v, torch.Tensor)}, frames.bounds)[0].numpy()
        assert np.abs(got["prior"] - torch_prior).max() <= 1e-4
        glass = inputs["glass_mask"] > 0.5
        assert glass.sum() > 50 and float(got["prior"][5][glass[0]].mean()) > 0.5  # the prior is valid on most glass
        # B's output is far from its prior, so the parity below covers the head: mean distance of B's point from
        # the prior's, on the glass where the prior is valid, in scene units. Measured on both test frames: the
        # randomised head 0.405; the 2-step head, not randomised, 7e-5. (Broken variant for the parity: the ONNX
        # graph exported before randomising, fed to the same comparison: coordinates off by 0.35.)
        prior = reference_result("analytic", {k: v[None] for k, v in frames[position].items()
                                              if isinstance(v, torch.Tensor)}, frames.bounds)
        where = prior["valid"][0, 0]
        offset = (expected["coordinates"] - prior["coordinates"][0]).norm(dim=0)[where]
        print(f"frame {index}: mean |B - prior| {float(offset.mean()):.4f} on {int(where.sum())} pixels")
        assert float(offset.mean()) > 0.1
        for name in ("coordinates", "ndc", "rbuffer_texture"):
            difference = np.abs(got[name] - expected[name].numpy()).max()  # one frame: no batch axis
            print(f"frame {index} {name}: max |onnx + numpy prior - torch| {difference:.2e}")
            assert difference <= 1e-4, name
        assert np.array_equal(got["valid"], expected["valid"].numpy())


def test_the_preview_runs_b_at_its_training_resolution_over_the_full_resolution_prior(synthetic_dataset, tmp_path,
                                                                                     one_torch_thread):
    """onnx_inference.predict_rbuffer at factor 2 (a preview twice the size B was trained at): at the sampled pixels
    it is B run on the sampled inputs, exactly; everywhere it is the full-resolution prior plus B's upsampled offset,
    so B of size none (the prior alone) gives the full-resolution prior at any factor, where upsampling the point
    itself would blur the refraction (bench/results/stage_speed.md)."""
    pytest.importorskip("onnxruntime")
    import numpy as np

    from ssnrb.formats import contract
    from ssnrb.formats.frames import generator_inputs, load_frame
    from ssnrb.ml.deploy.onnx import export_onnx
    from ssnrb.ssnrb_addon import onnx_inference

    trained, prior_only = tmp_path / "trained", tmp_path / "prior"
    train(synthetic_dataset, method="ssnrb", steps=2, out_dir=trained, base="analytic", **SETTINGS)
    save_random_head(trained)
    train(synthetic_dataset, method="ssnrb", size="none", out_dir=prior_only, base="analytic", device="cpu",
          progress=False)
    manifest = contract.read_manifest(synthetic_dataset)
    networks = {}
    for run in (trained, prior_only):
        export_onnx(run)
        networks[run.name] = onnx_inference.open_run_generator(run, threads=1)
    assert onnx_inference.trained_resolution(networks["trained"]) == 32
    index = contract.frames_of_split(manifest, "test")[0]
    inputs = generator_inputs(load_frame(synthetic_dataset, index, manifest), len(manifest["glass"]),
                              networks["trained"].bounds)
    glass = inputs["glass_mask"][0] > 0.5

    network = networks["trained"]
    full, half = (onnx_inference.predict_rbuffer(network, inputs, factor=factor) for factor in (1, 2))
    sampled = {name: value[None][..., 1::2, 1::2] for name, value in (("opaque", inputs["opaque"]),
                                                                      ("glass", inputs["glass"]),
                                                                      ("prior", full["prior"]))}
    at_samples = network.bounds.denormalise(network.run(sampled)["output"][0])
    difference = np.abs(half["coordinates"][:, 1::2, 1::2] - at_samples)[:, glass[1::2, 1::2]]
    assert glass[1::2, 1::2].sum() > 20 and difference.max() <= 1e-5
    # between the samples B's offset is interpolated: the randomised head moves B's point far from the prior's, and
    # at half resolution B lands near where it lands at full (broken variant: the offset dropped, the prior alone)
    prior_point = network.bounds.denormalise(full["prior"][:3])
    moved = float(np.linalg.norm(full["coordinates"] - prior_point, axis=0)[glass].mean())
    apart = float(np.linalg.norm(half["coordinates"] - full["coordinates"], axis=0)[glass].mean())
    print(f"B's point from the prior's {moved:.4f}, half resolution from full {apart:.4f}")
    assert moved > 0.1 and apart < 0.1 * moved

    network = networks["prior"]
    full, quarter = (onnx_inference.predict_rbuffer(network, inputs, factor=factor) for factor in (1, 4))
    assert np.array_equal(quarter["coordinates"][:, glass], full["coordinates"][:, glass])
    # the prior's own point upsampled from every 4th pixel instead: refraction is not smooth enough for that
    from ssnrb.image_space.upsample import glass_guide, guided_upsample

    position = full["prior"][None, :3]
    blurred = guided_upsample(position[..., 2::4, 2::4], glass_guide(inputs["glass"][None]), 4)[0]
    assert float(np.abs(network.bounds.denormalise(blurred) - full["coordinates"])[:, glass].mean()) > 0.01


def test_the_preview_s_prior_traces_a_large_frame_on_its_sample_grid(synthetic_dataset, tmp_path, monkeypatch):
    """onnx_inference.prior_and_stand_in (the preview's prior) takes analytic_prior.trace_every_for's grid for the
    frame's size: with the grid's threshold lowered so the 32-px test frame counts as large, it gives what the grid
    gives (k = 2), which is not the every-pixel trace; at the real threshold that frame is traced per pixel."""
    pytest.importorskip("onnxruntime")
    import numpy as np

    from ssnrb.formats import contract
    from ssnrb.formats.frames import generator_inputs, load_frame
    from ssnrb.image_space import analytic_prior
    from ssnrb.ml.deploy.onnx import export_onnx
    from ssnrb.ssnrb_addon import onnx_inference

    run = tmp_path / "prior"
    train(synthetic_dataset, method="ssnrb", size="none", out_dir=run, base="analytic", device="cpu", progress=False)
    export_onnx(run)
    network = onnx_inference.open_run_generator(run, threads=1)
    manifest = contract.read_manifest(synthetic_dataset)
    index = contract.frames_of_split(manifest, "test")[0]
    inputs = generator_inputs(load_frame(synthetic_dataset, index, manifest), len(manifest["glass"]), network.bounds)
    every_pixel = analytic_prior.prior_channels_and_stand_in(inputs, network.bounds)
    for got, want in zip(onnx_inference.prior_and_stand_in(network, inputs), every_pixel):
        assert np.array_equal(got, want)
    monkeypatch.setattr(analytic_prior, "PRIOR_TRACE_SIZE", 16)
    on_grid = analytic_prior.prior_channels_and_stand_in(inputs, network.bounds, trace_every=2)
    for got, want, full in zip(onnx_inference.prior_and_stand_in(network, inputs), on_grid, every_pixel):
        assert np.array_equal(got, want) and not np.array_equal(got, full)
