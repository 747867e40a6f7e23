"""torchrun with 2 processes (gloo on the CPU) trains the curve of one process with the same global batch.

The two are not bit-identical by design (ml/train/distributed.py): the loss terms are masked means,
one process divides by the whole batch's glass pixels, each rank by its own share's, and
DDP averages the ranks' gradients with equal weights. What is exact is that each logged
distributed loss is the mean over the two shares' losses at the same weights; that is
checked at the step after a resume, where the weights are known from the checkpoint.

Measured (1 CPU thread per process, synthetic 16 frames at 16x16, xs, global batch 4,
lr 2e-3): at the logged steps 1, 10, 20, 30, 40 the train losses of the two runs differ by
at most 0.39 % (step 1, where only the masked-mean weighting differs), at every step of
the first 50 by at most 1.1 % (0.0023 absolute), the val losses at step 40 by 0.25 %; the
gap grows as the trajectories drift apart (9 % by step 105), so the test compares the
first 40 steps against a 2 % tolerance. The mean-of-shares check matched to 0.0 (the
whole batch's loss differs by 9e-4 there). The module takes ~14 s on 2 shared cores (26 s
at a load average of 9), almost all of it two torchrun start-ups.
"""

import os
import subprocess
import sys

import pytest
import torch

from synthetic_dataset import write_synthetic_dataset
from ssnrb.errors import SsnrbError
from ssnrb.ml.train import distributed
from ssnrb.ml.models.checkpoint import list_checkpoints, load_checkpoint, load_generator
from ssnrb.ml.data.frames import RefractionFrames
from ssnrb.ml.models.losses import generator_loss
from ssnrb.ml.train.loop import batch_positions, read_log
from ssnrb.ml.train.train_generator import train

STEPS, RESUME_AT, BATCH, LR, SEED = 40, 20, 4, 2e-3, 0
RELATIVE_TOLERANCE = 0.02


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ddp") / "dataset"
    write_synthetic_dataset(folder, frames=16, resolution=16)
    return folder


def _torchrun(dataset, run_dir, steps, resume=False):
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--standalone",
               "-m", "ssnrb", "train", str(dataset), "--size", "xs", "--steps", str(steps),
               "--batch-size", str(BATCH), "--lr", str(LR), "--seed", str(SEED), "--device", "cpu",
               "--out", str(run_dir)] + (["--resume"] if resume else [])
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.fixture(scope="module")
def runs(small_dataset, tmp_path_factory, one_torch_thread):
    folder = tmp_path_factory.mktemp("runs")
    single = folder / "single"
    train(small_dataset, method="ssnrb", size="xs", steps=STEPS, out_dir=single, device="cpu", seed=SEED,
          batch_size=BATCH, lr=LR, progress=False)
    ranked = folder / "ranked"
    first = _torchrun(small_dataset, ranked, RESUME_AT)
    resumed = _torchrun(small_dataset, ranked, STEPS, resume=True)
    return single, ranked, first.stdout + resumed.stdout


def _by_step(run_dir, split):
    entries = [e for e in read_log(run_dir) if e["split"] == split]
    steps = [e["step"] for e in entries]
    assert len(steps) == len(set(steps)), f"duplicated log lines in {run_dir}: {steps}"
    return {e["step"]: e for e in entries}


def test_two_processes_follow_the_one_process_curve(runs):
    single, ranked, _ = runs
    one, two = _by_step(single, "train"), _by_step(ranked, "train")
    assert sorted(two) == [1, 10, 20, 21, 30, 40]  # resumed at 20: its first step is logged too
    common = sorted(set(one) & set(two))
    assert common == [1, 10, 20, 30, 40]
    gaps = {s: abs(one[s]["loss"] - two[s]["loss"]) / one[s]["loss"] for s in common}
    assert max(gaps.values()) <= RELATIVE_TOLERANCE, gaps
    assert two[40]["loss"] < 0.8 * two[1]["loss"]  # and it does learn
    val_one, val_two = _by_step(single, "val"), _by_step(ranked, "val")
    assert sorted(val_two) == [RESUME_AT, STEPS]
    assert abs(val_one[STEPS]["loss"] - val_two[STEPS]["loss"]) <= RELATIVE_TOLERANCE * val_one[STEPS]["loss"]


def test_each_logged_loss_is_the_mean_of_the_two_shares(runs, small_dataset):
    """At step RESUME_AT + 1 the weights are the checkpoint's: recompute both ranks' losses here."""
    _, ranked, _ = runs
    model, config, _ = load_checkpoint(ranked / f"step_{RESUME_AT:07d}.json")
    settings = config["train"]
    frames = RefractionFrames(small_dataset, "train")
    positions = batch_positions(SEED, RESUME_AT, len(frames), BATCH)

    def loss_of(share):
        batch = frames.batch(share)
        with torch.no_grad():
            output = model(batch["opaque"], batch["glass"])
        loss, _ = generator_loss("ssnrb", output, batch, frames.bounds, settings["tv_weight"],
                                 world_weight=settings["world_weight"], ndc_weight=settings["ndc_weight"])
        return float(loss)

    shares = [distributed.rank_share(distributed.Launch(rank, rank, 2), positions) for rank in (0, 1)]
    assert sorted(shares[0] + shares[1]) == sorted(positions) and len(shares[0]) == len(shares[1]) == BATCH // 2
    logged = _by_step(ranked, "train")[RESUME_AT + 1]["loss"]
    expected = (loss_of(shares[0]) + loss_of(shares[1])) / 2
    assert abs(logged - expected) <= 1e-5, (logged, expected, loss_of(positions))


def test_rank_zero_alone_writes_the_run_folder(runs, small_dataset):
    single, ranked, stdout = runs
    stems = [f"step_{step:07d}" for step in (RESUME_AT, STEPS)]
    expected = {"log.jsonl"} | {stem + suffix for stem in stems
                                for suffix in (".json", ".safetensors", ".optimizer.safetensors")}
    assert {p.name for p in ranked.iterdir()} == expected  # no temporaries, no per-rank copies
    assert [p.name for p in list_checkpoints(ranked)] == [stem + ".json" for stem in stems]
    assert stdout.count("trained ssnrb/xs") == 2  # one report per launch: rank 0's
    # the same format as a one-process checkpoint (no DDP "module." prefix): it loads and predicts
    model = load_generator(ranked)
    reference = load_generator(single)
    assert set(model.state_dict()) == set(reference.state_dict())
    frame = RefractionFrames(small_dataset, "val")[0]
    with torch.no_grad():
        prediction = model(frame["opaque"][None], frame["glass"][None])
    assert prediction.shape[-2:] == (16, 16) and torch.isfinite(prediction).all()


def test_the_global_batch_must_split_evenly_over_the_ranks(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    launch = distributed.launch_from_environment()
    assert launch == distributed.Launch(rank=1, local_rank=1, world_size=2) and not launch.is_main
    distributed.check_batch_size(launch, 4)
    with pytest.raises(SsnrbError, match="multiple of 2"):
        distributed.check_batch_size(launch, 3)
    assert distributed.rank_share(launch, [5, 6, 7, 8]) == [6, 8]


def test_a_broken_torchrun_environment_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert not distributed.launch_from_environment().distributed  # a plain run
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("RANK", raising=False)
    with pytest.raises(SsnrbError, match="torchrun"):
        distributed.launch_from_environment()
    monkeypatch.setenv("RANK", "5")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(SsnrbError, match="outside 0..1"):
        distributed.launch_from_environment()
