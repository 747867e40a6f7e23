"""Training B on the synthetic scene: the loss falls, resume continues the same curve, the CLI works.

Measured (1 CPU thread): 300 steps of ssnrb/xs at 32x32, batch 4, lr 2e-3 take ~14 s; the
mean loss of the last 10 steps is ~5x below that of the first 10, and the val R-buffer's L1
against the ray-traced albedo is ~0.12 against identity's ~0.23.
"""

import json
import shutil

import numpy as np
import pytest
import torch

from synthetic_dataset import synthetic_dataset, write_synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.ml.models.checkpoint import list_checkpoints
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.models.inference import predict_rbuffer
from ssnrb.ml.models.losses import generator_loss
from ssnrb.ml.eval.rbuffer_metrics import evaluate_split
from ssnrb.ml.train.loop import batch_positions, learning_rate, restore_rng_state, rng_state
from ssnrb.formats.run_folder import read_log
from ssnrb.ml.train.train_generator import train

SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=2e-3, log_every=1, val_every=150, checkpoint_every=150,
                progress=False)
# the loss-curve and resume checks were measured on the opaque base (the analytic base starts at the
# prior, where on this synthetic scene the loss is already near its floor: tests/test_analytic_base.py)
OPAQUE_BASE = {**SETTINGS, "base": "opaque"}


def _train_losses(run_dir) -> dict[int, float]:
    return {entry["step"]: entry["loss"] for entry in read_log(run_dir) if entry["split"] == "train"}


@pytest.fixture(scope="module")
def trained_run(synthetic_dataset, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "ssnrb"
    summary = train(synthetic_dataset, method="ssnrb", steps=300, out_dir=run_dir, **OPAQUE_BASE)
    return run_dir, summary


def test_a_few_hundred_steps_cut_the_loss_at_least_threefold(trained_run, synthetic_dataset):
    run_dir, summary = trained_run
    losses = _train_losses(run_dir)
    assert sorted(losses) == list(range(1, 301))
    first = sum(losses[s] for s in range(1, 11)) / 10
    last = sum(losses[s] for s in range(291, 301)) / 10
    assert first / last >= 3.0, (first, last)
    validation = [e for e in read_log(run_dir) if e["split"] == "val"]
    assert [e["step"] for e in validation] == [150, 300]
    assert validation[-1]["coordinate_error"] < validation[0]["coordinate_error"]
    # B has learned refraction: its R-buffer is clearly closer to the ray-traced albedo than ignoring it
    identity = evaluate_split("identity", RefractionFrames(synthetic_dataset, "val"))
    assert validation[-1]["albedo_l1"] < 0.75 * identity["albedo_l1"], (validation[-1], identity)
    assert summary["step"] == 300 and summary["checkpoint"].endswith("step_0000300.json")


def test_resume_from_a_mid_checkpoint_reproduces_the_uninterrupted_curve(trained_run, synthetic_dataset, tmp_path):
    run_dir, _ = trained_run
    interrupted = tmp_path / "interrupted"
    interrupted.mkdir()
    for path in run_dir.glob("step_0000150*"):
        shutil.copy(path, interrupted / path.name)
    shutil.copy(run_dir / "log.jsonl", interrupted / "log.jsonl")  # holds steps past 150: resume must cut them
    train(synthetic_dataset, method="ssnrb", out_dir=interrupted, resume=True, **OPAQUE_BASE)
    uninterrupted, resumed = _train_losses(run_dir), _train_losses(interrupted)
    assert sorted(resumed) == list(range(1, 301))
    assert max(abs(uninterrupted[s] - resumed[s]) for s in range(151, 301)) <= 1e-6


def test_data_order_is_a_function_of_seed_and_step():
    epoch = [p for step in range(4) for p in batch_positions(5, step, 16, 4)]
    assert sorted(epoch) == list(range(16))  # one epoch visits every frame once
    assert batch_positions(5, 9, 16, 4) == batch_positions(5, 9, 16, 4) != batch_positions(6, 9, 16, 4)


@pytest.mark.parametrize("steps", [7, 40, 500])
def test_the_onecycle_schedule_follows_torchs_one_cycle_lr(steps):
    peak = 2e-3
    optimizer = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=peak)
    reference = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=peak, total_steps=steps)
    expected = []
    for _ in range(steps):
        expected.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        reference.step()
    ours = [learning_rate(step, peak, 50, steps, "onecycle") for step in range(steps)]
    np.testing.assert_allclose(ours, expected, rtol=1e-6)
    assert learning_rate(steps // 2, peak, 50, steps) != ours[steps // 2]  # cosine stays the default


def test_rng_states_survive_the_json_checkpoint():
    torch.manual_seed(3)
    np.random.seed(4)
    saved = json.loads(json.dumps(rng_state()))
    expected = (torch.rand(4), np.random.rand(4))
    torch.manual_seed(99)
    np.random.seed(99)
    restore_rng_state(saved)
    assert torch.equal(torch.rand(4), expected[0]) and np.array_equal(np.random.rand(4), expected[1])


def test_inference_from_the_checkpoint_gives_the_rbuffer(trained_run, synthetic_dataset):
    run_dir, _ = trained_run
    frames = RefractionFrames(synthetic_dataset, "test")
    result = predict_rbuffer(run_dir, frames[0])
    assert tuple(result["coordinates"].shape) == (3, 32, 32) and tuple(result["ndc"].shape) == (2, 32, 32)
    assert tuple(result["rbuffer_texture"].shape) == (3, 32, 32) and result["valid"].dtype == torch.bool
    glass = frames[0]["glass_mask"] > 0.5
    assert bool((result["valid"] <= glass).all()) and float(result["valid"].float().sum()) > 0
    assert float(result["rbuffer_texture"][(~glass).expand(3, -1, -1)].abs().max()) == 0.0
    batched = predict_rbuffer(run_dir, frames.batch([0, 1]))
    assert torch.allclose(batched["coordinates"][0], result["coordinates"], atol=1e-5)


@pytest.mark.parametrize("method", ["screen", "uv"])
def test_baselines_train_and_validate(method, synthetic_dataset, tmp_path):
    summary = train(synthetic_dataset, method=method, steps=20, out_dir=tmp_path / method,
                    **{**SETTINGS, "val_every": 20})
    losses = _train_losses(tmp_path / method)
    assert all(v == v for v in losses.values()) and losses[20] < losses[1]
    expected = {"screen": "ndc_error", "uv": "index_accuracy"}[method]
    assert summary["val"][expected] is not None and summary["val"]["albedo_l1"] is not None


def test_a_time_budget_ends_with_a_checkpoint_and_a_finished_run_resumes_to_nothing(synthetic_dataset, tmp_path):
    run_dir = tmp_path / "timed"
    summary = train(synthetic_dataset, method="ssnrb", minutes=0.01, out_dir=run_dir, **SETTINGS)
    assert summary["step"] >= 1 and list_checkpoints(run_dir)[-1].name == f"step_{summary['step']:07d}.json"
    again = train(synthetic_dataset, method="ssnrb", steps=summary["step"], out_dir=run_dir, resume=True, **SETTINGS)
    assert again["step"] == summary["step"] and again["train_loss"] is None
    assert again["checkpoint"] == summary["checkpoint"]


def test_bad_input_is_refused_early(synthetic_dataset, tmp_path, trained_run):
    with pytest.raises(SsnrbError, match="already holds checkpoints"):
        train(synthetic_dataset, method="ssnrb", steps=5, out_dir=trained_run[0], **SETTINGS)
    with pytest.raises(SsnrbError, match="a 'ssnrb' checkpoint, not 'screen'"):
        train(synthetic_dataset, method="screen", steps=5, out_dir=trained_run[0], resume=True, **SETTINGS)
    with pytest.raises(SsnrbError, match="onecycle schedule needs a step budget"):
        train(synthetic_dataset, method="ssnrb", minutes=1, schedule="onecycle", out_dir=tmp_path / "c", **SETTINGS)
    with pytest.raises(SsnrbError, match="unknown learning-rate schedule 'linear'"):
        train(synthetic_dataset, method="ssnrb", steps=5, schedule="linear", out_dir=tmp_path / "c", **SETTINGS)
    with pytest.raises(SsnrbError, match="unknown model size 'xxl'"):
        train(synthetic_dataset, method="ssnrb", steps=5, out_dir=tmp_path / "a", **{**SETTINGS, "size": "xxl"})
    unseen = tmp_path / "glass_out_of_view"
    write_synthetic_dataset(unseen, frames=10, resolution=16, texture_scale=2, spheres=((40.0, 40.0, 1.0, 0.5, 1.5),))
    with pytest.raises(SsnrbError, match="no training frame has a glass pixel"):
        train(unseen, method="ssnrb", steps=5, out_dir=tmp_path / "b", **SETTINGS)
    assert list_checkpoints(tmp_path / "b") == []


def test_the_cli_train_verb(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "cli_run"
    code = main(["train", str(synthetic_dataset), "--method", "ssnrb", "--size", "xs", "--steps", "3",
                 "--out", str(out), "--device", "cpu", "--batch-size", "2"])
    assert code == 0
    assert "trained ssnrb/xs" in capsys.readouterr().out
    assert [p.name for p in list_checkpoints(out)] == ["step_0000003.json"]


def test_the_ndc_term_is_zero_at_the_target_and_finite_behind_the_camera(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch([0, 1])
    exact = frames.bounds.normalise(batch["target_position"])
    _, parts = generator_loss("ssnrb", exact, batch, frames.bounds, tv_weight=0.0)
    assert parts["world_l1"] < 1e-6 and parts["ndc_l1"] < 1e-4
    # every prediction 1 unit behind the camera: no NaN, finite loss and gradient, and the NDC
    # term leaves those pixels to the world term (whose gradient pulls them back)
    camera = torch.linalg.inv(batch["V"])
    behind = camera[:, :3, 3] + camera[:, :3, 2]  # the camera looks down -Z
    predicted = frames.bounds.normalise(behind[:, :, None, None].expand_as(exact).contiguous()).requires_grad_()
    loss, parts = generator_loss("ssnrb", predicted, batch, frames.bounds, tv_weight=0.01)
    loss.backward()
    assert torch.isfinite(loss) and bool(torch.isfinite(predicted.grad).all())
    assert parts["ndc_l1"] == 0.0 and parts["world_l1"] > 0.1 and float(predicted.grad.abs().max()) < 1.0
