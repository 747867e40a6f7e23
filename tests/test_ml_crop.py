"""Training B on crops around glass (``train(crop=N)``, ``ssnrb train --crop N``).

Crops hold glass, cut every pixel-grid array at the same window, leave what the loss
measures unchanged on that window, and are a function of (seed, step): a resumed crop run
follows the uninterrupted curve. Validation stays on full frames.
"""

import shutil

import pytest
import torch

from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.ml.data.crops import PIXEL_GRID_ARRAYS, crop_batch, crop_windows
from ssnrb.formats.frames import OPAQUE_INPUT_LAYOUT, layout_slice
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.refraction.prior import FramesWithPrior
from ssnrb.ml.models.losses import generator_loss
from ssnrb.formats.run_folder import read_log
from ssnrb.ml.train.train_generator import train

CROP = 16
SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=2e-3, log_every=1, val_every=20, checkpoint_every=20,
                progress=False, crop=CROP, warmup_steps=10, base="opaque")  # about crops: the plain base


def test_crops_hold_glass_and_cut_every_array_at_the_same_window(synthetic_dataset):
    frames = FramesWithPrior(RefractionFrames(synthetic_dataset, "train"))  # the analytic base's prior is cut too
    batch = frames.batch(range(8))
    present = [name for name in PIXEL_GRID_ARRAYS if name in batch]
    assert set(PIXEL_GRID_ARRAYS) - set(present) == {"glass_slot"}  # a peel batch's only (test_glass_peels trains one)
    for step in range(5):
        windows = crop_windows(batch["glass_mask"], CROP, seed=0, step=step)
        cropped = crop_batch(batch, CROP, seed=0, step=step)
        for sample, (top, left) in enumerate(windows):
            assert 0 <= top <= 32 - CROP and 0 <= left <= 32 - CROP
            assert float(cropped["glass_mask"][sample].sum()) >= 10  # a glass pixel is the centre, and its sphere
            for name in present:
                assert cropped[name].shape[-2:] == (CROP, CROP)
                assert torch.equal(cropped[name][sample], batch[name][sample, ..., top:top + CROP, left:left + CROP])
        for name in ("screen", "V", "P"):  # the lookup texture and the camera stay whole
            assert torch.equal(cropped[name], batch[name])
    assert crop_windows(batch["glass_mask"], CROP, 0, 3) == crop_windows(batch["glass_mask"], CROP, 0, 3)
    assert crop_windows(batch["glass_mask"], CROP, 0, 3) != crop_windows(batch["glass_mask"], CROP, 1, 3)
    # a crop larger than the frame is the frame
    assert torch.equal(crop_batch(batch, 64, 0, 0)["target_position"], batch["target_position"])


@pytest.mark.parametrize("method", ["ssnrb", "hybrid"])
def test_the_loss_of_a_crop_is_the_full_frame_loss_on_that_window(synthetic_dataset, method):
    """No pixel coordinate enters the loss: a crop measures exactly what the full frame does on its pixels."""
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch([0, 1])
    torch.manual_seed(0)
    position = batch["opaque"][:, layout_slice(OPAQUE_INPUT_LAYOUT, "position")]
    extra = torch.randn(2, 5 if method == "hybrid" else 0, 32, 32)
    prediction = torch.cat([position + 0.05 * torch.randn_like(position), extra], dim=1)
    top_left = crop_windows(batch["glass_mask"], CROP, seed=0, step=0)
    cropped = crop_batch(batch, CROP, seed=0, step=0)
    cropped_prediction = torch.stack([prediction[i, :, t:t + CROP, l:l + CROP] for i, (t, l) in enumerate(top_left)])
    window = torch.zeros_like(batch["glass_mask"])
    for sample, (top, left) in enumerate(top_left):
        window[sample, :, top:top + CROP, left:left + CROP] = 1.0
    masked = {**batch, "glass_mask": batch["glass_mask"] * window}
    _, on_crop = generator_loss(method, cropped_prediction, cropped, frames.bounds, tv_weight=0.0)
    _, on_window = generator_loss(method, prediction, masked, frames.bounds, tv_weight=0.0)
    for part in ("world_l1", "ndc_l1") + (("uv_l1", "cross_entropy") if method == "hybrid" else ()):
        assert on_crop[part] == pytest.approx(on_window[part], rel=1e-5, abs=1e-7), part
    assert on_crop["ndc_l1"] > 0.01  # the comparison is not between two zeros


@pytest.fixture(scope="module")
def crop_run(synthetic_dataset, tmp_path_factory, one_torch_thread):
    run_dir = tmp_path_factory.mktemp("runs") / "crop"
    summary = train(synthetic_dataset, method="ssnrb", steps=40, out_dir=run_dir, **SETTINGS)
    return run_dir, summary


def _train_losses(run_dir) -> dict[int, float]:
    return {entry["step"]: entry["loss"] for entry in read_log(run_dir) if entry["split"] == "train"}


def test_crop_training_runs_and_validates_on_full_frames(crop_run):
    run_dir, summary = crop_run
    losses = _train_losses(run_dir)
    assert sorted(losses) == list(range(1, 41))
    # B starts at its base (the point straight behind the glass); the same run with lr 1e-12, which cannot
    # learn, measured 0.96 (batch-to-batch noise), this one 0.81: the bound is halfway
    assert sum(losses[s] for s in range(36, 41)) < 0.89 * sum(losses[s] for s in range(1, 6))
    assert summary["val"]["albedo_l1"] is not None and summary["val"]["r_l1"] is not None


def test_a_resumed_crop_run_follows_the_uninterrupted_curve(crop_run, synthetic_dataset, tmp_path):
    run_dir, _ = crop_run
    interrupted = tmp_path / "interrupted"
    interrupted.mkdir()
    for path in run_dir.glob("step_0000020*"):
        shutil.copy(path, interrupted / path.name)
    shutil.copy(run_dir / "log.jsonl", interrupted / "log.jsonl")
    # the crop size comes from the checkpoint: resuming without it must not train on full frames
    train(synthetic_dataset, method="ssnrb", out_dir=interrupted, resume=True,
          **{**SETTINGS, "crop": None})
    uninterrupted, resumed = _train_losses(run_dir), _train_losses(interrupted)
    assert sorted(resumed) == list(range(1, 41))
    assert max(abs(uninterrupted[s] - resumed[s]) for s in range(21, 41)) <= 1e-6


def test_the_cli_takes_crop_and_refuses_a_tiny_one(synthetic_dataset, tmp_path, capsys):
    code = main(["train", str(synthetic_dataset), "--method", "hybrid", "--size", "xs", "--steps", "2",
                 "--crop", "16", "--out", str(tmp_path / "cli"), "--device", "cpu", "--batch-size", "2"])
    assert code == 0 and "trained hybrid/xs" in capsys.readouterr().out
    with pytest.raises(SsnrbError, match="crop must be at least 4"):
        train(synthetic_dataset, method="ssnrb", steps=2, out_dir=tmp_path / "tiny", **{**SETTINGS, "crop": 2})


def _saved_crop(run_dir):
    from ssnrb.ml.models.checkpoint import list_checkpoints
    import json

    return json.loads(list_checkpoints(run_dir)[-1].read_text(encoding="utf-8"))["train"]["crop"]


def test_the_cli_crops_by_default_from_64_px_and_0_means_full_frames(synthetic_dataset, tmp_path):
    from synthetic_dataset import write_synthetic_dataset
    from ssnrb.ml.train.train_generator import default_crop

    assert (default_crop(32), default_crop(64), default_crop(128), default_crop(256)) == (None, 32, 64, 128)
    large = tmp_path / "large"
    write_synthetic_dataset(large, frames=8, resolution=64)
    common = ["--method", "ssnrb", "--size", "xs", "--steps", "1", "--device", "cpu", "--batch-size", "2"]
    for dataset, flags, expected in ((large, [], 32), (large, ["--crop", "0"], None),
                                     (synthetic_dataset, [], None)):  # 32 px: full frames
        out = tmp_path / f"run_{len(flags)}_{dataset.name}"
        assert main(["train", str(dataset), *common, *flags, "--out", str(out)]) == 0
        assert _saved_crop(out) == expected
