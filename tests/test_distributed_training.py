"""torchrun with 2 processes (gloo on the CPU) computes what one process computes on the same global batch.

Each rank's loss is its share of the global batch's masked means (the loop counts masked
pixels over every rank, ml/train/loop.py), so the 2-process run takes the same optimiser
steps as one process. The reference is worked out here, independently of the loop: two
shares emulated in one process, each loss divided by the counts of both shares, summed,
one AdamW step. The weights of torchrun after steps well past the 50-step warm-up (where the
learning rate is at its largest and AdamW's moments are no longer dominated by the first
steps) must match it to 1e-5; the resume in the middle of the torchrun run must not change
that. One process matches the same emulation with one share to 1e-5. One share and two
differ only by float summation order, which training amplifies from step 30 on, by an amount
that follows the CPU's kernels (at step 70: 0.0039 on an AVX2 machine, 0.018 on one with
AVX-512). So that pair, and one process's logged losses against two processes', are compared
at step EARLY = 20, before the growth: 6.7e-8 apart there (AVX-512), against 1.3e-3 for per-rank
means instead of the global mean.
"""

import copy
import os
import subprocess
import sys

import pytest
import torch

from synthetic_dataset import write_synthetic_dataset
from ssnrb.errors import SsnrbError
from ssnrb.ml.train import distributed
from ssnrb.ml.models.checkpoint import list_checkpoints, load_generator
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.models.build import build_generator
from ssnrb.ml.models.generator import GeneratorConfig
from ssnrb.ml.models.losses import counts_summed_by, generator_loss
from ssnrb.ml.train.loop import batch_positions, learning_rate
from ssnrb.formats.run_folder import read_log
from ssnrb.ml.train.train_generator import train

STEPS, RESUME_AT, BATCH, LR, SEED = 70, 60, 4, 2e-3, 0
WARMUP, TV_WEIGHT, WORLD_WEIGHT = 50, 0.01, 0.1
WEIGHT_TOLERANCE = 1e-5
EARLY = 20  # a step before float summation order grows (see the docstring)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ddp") / "dataset"
    write_synthetic_dataset(folder, frames=16, resolution=16)
    return folder


def _torchrun(dataset, run_dir, steps, resume=False):
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--standalone",
               "-m", "ssnrb", "train", str(dataset), "--size", "xs", "--steps", str(steps),
               "--batch-size", str(BATCH), "--lr", str(LR), "--seed", str(SEED), "--device", "cpu", "--base", "opaque",
               "--no-gate", "--out", str(run_dir)] + (["--resume"] if resume else [])
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.fixture(scope="module")
def runs(small_dataset, tmp_path_factory, one_torch_thread):
    folder = tmp_path_factory.mktemp("runs")
    single = folder / "single"
    train(small_dataset, method="ssnrb", size="xs", steps=STEPS, out_dir=single, device="cpu", seed=SEED,
          batch_size=BATCH, lr=LR, tv_weight=TV_WEIGHT, world_weight=WORLD_WEIGHT, warmup_steps=WARMUP,
          base="opaque", progress=False)
    ranked = folder / "ranked"
    first = _torchrun(small_dataset, ranked, RESUME_AT)
    resumed = _torchrun(small_dataset, ranked, STEPS, resume=True)
    return single, ranked, first.stdout + resumed.stdout


def _by_step(run_dir, split):
    entries = [e for e in read_log(run_dir) if e["split"] == split]
    steps = [e["step"] for e in entries]
    assert len(steps) == len(set(steps)), f"duplicated log lines in {run_dir}: {steps}"
    return {e["step"]: e for e in entries}


def _emulated_step(model, optimizer, frames, step: int, total_steps: int, ranks: int = 2) -> None:
    """One optimiser step of ``ranks``-rank training, in one process: each share's loss over all shares' counts."""
    for group in optimizer.param_groups:
        group["lr"] = learning_rate(step, LR, WARMUP, total_steps)
    positions = batch_positions(SEED, step, len(frames), BATCH)
    shares = [frames.batch(positions[rank::ranks]) for rank in range(ranks)]

    def share_loss(batch, total):
        with counts_summed_by(total):
            output = model(batch["opaque"], batch["glass"])
            return generator_loss("ssnrb", output, batch, frames.bounds, TV_WEIGHT, world_weight=WORLD_WEIGHT)[0]

    counts = []  # each masked mean's count, per share, in the order the loss asks for them
    for batch in shares:
        recorded = []
        with torch.no_grad():
            share_loss(batch, lambda count, recorded=recorded: recorded.append(count.detach()) or count)
        counts.append(recorded)
    totals = [sum(per_share) for per_share in zip(*counts)]
    loss = 0.0
    for batch in shares:
        calls = iter(totals)
        loss = loss + share_loss(batch, lambda count: next(calls))
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()


def emulated_two_rank_weights(dataset) -> dict[str, dict[str, torch.Tensor]]:
    """B's weights after STEPS steps of the mathematics of 2-rank training, without the loop.

    "straight": one budget of STEPS; "resumed": a budget of RESUME_AT, then resumed with
    STEPS (the cosine schedule follows the budget, so the two part after the warm-up);
    "one_share": the straight budget with the whole batch as one share (one process);
    "two_shares_early" and "one_share_early": the weights after EARLY steps, two shares and one.
    """
    frames = RefractionFrames(dataset, "train")
    torch.manual_seed(SEED)
    config = GeneratorConfig.for_size("ssnrb", "xs", num_objects=frames.num_objects, bounds=frames.manifest["bounds"],
                                      base="opaque")
    model = build_generator(config).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=1e-4)
    out = {}
    for step in range(WARMUP):  # the schedules agree up to here
        _emulated_step(model, optimizer, frames, step, STEPS)
        if step + 1 == EARLY:
            out["two_shares_early"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for name, budget in (("straight", lambda step: STEPS), ("resumed", lambda step: RESUME_AT if step < RESUME_AT
                                                                      else STEPS)):
        branch_model, branch_optimizer = copy.deepcopy((model, optimizer))
        for step in range(WARMUP, STEPS):
            _emulated_step(branch_model, branch_optimizer, frames, step, budget(step))
        out[name] = {k: v.detach().clone() for k, v in branch_model.state_dict().items()}
    torch.manual_seed(SEED)
    model = build_generator(config).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=1e-4)
    for step in range(STEPS):
        _emulated_step(model, optimizer, frames, step, STEPS, ranks=1)
        if step + 1 == EARLY:
            out["one_share_early"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
    out["one_share"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return out


def _max_difference(a: dict, b: dict) -> float:
    assert set(a) == set(b)
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


@pytest.fixture(scope="module")
def emulated(small_dataset, one_torch_thread):
    return emulated_two_rank_weights(small_dataset)


def test_one_process_equals_its_emulation_and_follows_the_two_ranks(runs, emulated):
    single, _, _ = runs
    weights = load_generator(single).state_dict()
    assert _max_difference(weights, emulated["one_share"]) <= WEIGHT_TOLERANCE
    assert _max_difference(emulated["one_share_early"], emulated["two_shares_early"]) <= WEIGHT_TOLERANCE


def test_two_processes_equal_the_emulated_two_ranks(runs, emulated):
    _, ranked, _ = runs
    weights = load_generator(ranked).state_dict()
    assert _max_difference(weights, emulated["resumed"]) <= WEIGHT_TOLERANCE
    initial = load_generator(ranked / f"step_{RESUME_AT:07d}.json").state_dict()
    assert _max_difference(weights, initial) > 100 * WEIGHT_TOLERANCE  # the steps after the resume moved it


def test_the_logged_losses_are_the_global_batch_losses(runs):
    single, ranked, _ = runs
    one, two = _by_step(single, "train"), _by_step(ranked, "train")
    assert sorted(two) == [1, 10, 20, 30, 40, 50, 60, 61, 70]  # resumed at 60: its first step is logged too
    early = sorted(set(one) & set(two) & set(range(EARLY + 1)))  # before float summation order grows
    assert early == [1, 10, 20]
    for step in early:
        assert abs(one[step]["loss"] - two[step]["loss"]) <= 1e-5 * one[step]["loss"], step
    assert two[STEPS]["loss"] < 0.8 * two[1]["loss"]  # and it does learn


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
