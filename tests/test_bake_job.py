"""The trainer child process: progress, cancel by SIGINT with a checkpoint, resume, errors surfaced."""

import json
import signal
import sys
import time

import pytest
from blender_scenes import export, write_scene

from ssnrb.ssnrb_addon import bake_job


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("job")
    blend = write_scene(root / "scene.blend", glass=("sphere",), orbit=True)
    assert export(blend, root / "data", "--no-beauty", frames=12, res=32) == 0
    return root / "data"


def _train_job(dataset, run, steps):
    args = ["--method", "ssnrb", "--size", "xs", "--steps", str(steps), "--device", "cpu"]
    step = bake_job.Step("train", bake_job.train_command(sys.executable, str(dataset), str(run), args),
                         run / "logs" / "train.log", total=steps)
    return bake_job.BakeJob(dataset=dataset, run=run, steps=[step], logs_dir=run / "logs")


def _steps_logged(run):
    return [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()
            if json.loads(line).get("split") == "train"]


def test_progress_cancel_and_resume(dataset, tmp_path):
    from ssnrb.ml.models.checkpoint import list_checkpoints, read_checkpoint_config
    from ssnrb.ml.train.loop import Cadence

    run = tmp_path / "run"
    job = _train_job(dataset, run, steps=100000)
    job.start()
    seen = []
    deadline = time.time() + 120
    while time.time() < deadline and (not seen or seen[-1] < 30):
        status = job.poll()
        assert status.state == "running", status.message
        seen.append(status.done)
        time.sleep(0.2)
    assert seen[-1] >= 30 and seen == sorted(seen), "progress must rise step by step"
    assert job.status.loss is not None and job.status.eta_seconds is not None
    # SIGINT, then SIGKILL after the grace period: a long grace, so a slow checkpoint on a loaded machine still
    # ends by the SIGINT; what is checked is the signal path, not the time it took
    status = job.cancel(grace_seconds=60)
    assert status.state == "cancelled"
    # the trainer died of the cancel's SIGINT (Python re-raises an uncaught KeyboardInterrupt as SIGINT: -2;
    # SIGKILL after the grace period reads -9) after the loop's `except KeyboardInterrupt` saved and re-raised
    assert job._process.returncode == -signal.SIGINT, f"exit {job._process.returncode}, not SIGINT's"
    log_tail = (run / "logs" / "train.log").read_text(errors="replace").strip().splitlines()[-1]
    assert log_tail.startswith("KeyboardInterrupt"), log_tail
    # the checkpoint is the interrupt's, at the step it stopped: at or after the last logged step, before the
    # next (steps are logged every log_every; the periodic checkpoints are far later)
    logged = max(_steps_logged(run))
    checkpoints = list_checkpoints(run)
    assert checkpoints, "the trainer checkpoints when it is interrupted"
    stopped_at = read_checkpoint_config(checkpoints[-1])["step"]
    assert logged <= stopped_at < logged + Cadence.log_every < Cadence.checkpoint_every, (logged, stopped_at)

    resumed = _train_job(dataset, run, steps=stopped_at + 20)
    assert "--resume" in resumed.steps[0].command
    resumed.start()
    assert resumed.wait(poll_seconds=0.2).state == "done", resumed.status.message
    # the end says where the time went, per phase
    assert set(resumed.phase_seconds) == {"train"} and resumed.phase_seconds["train"] > 0
    assert resumed.status.message == f"bake finished: {run} (train {resumed.phase_seconds['train']:.0f} s)"
    steps = _steps_logged(run)
    # the resumed run starts from the interrupt's checkpoint: its first logged step is the one after it
    assert stopped_at + 1 in steps and max(steps) == stopped_at + 20 and steps == sorted(steps), \
        "resume continues the same curve"


def test_failing_child_surfaces_its_error(tmp_path):
    job = _train_job(tmp_path / "no_dataset_here", tmp_path / "run", steps=10)
    job.start()
    status = job.wait(poll_seconds=0.1)
    assert status.state == "failed"
    assert "no_dataset_here" in status.message and "train.log" in status.message


def test_trainer_python_without_torch_is_refused_with_the_install_command(tmp_path):
    python = tmp_path / "python-without-torch"
    python.write_text("#!/bin/sh\nexec /usr/bin/env python3 -I -c 'import torch' \"$@\"\n")
    python.chmod(0o755)
    message = bake_job.torch_problem(str(python))
    assert message and "cannot import torch" in message and "pip install torch==2.13.0" in message


def test_training_takes_sigint_back_when_it_arrives_ignored():
    # `nohup blender ...` (or any background job of a script) starts the trainer with SIGINT ignored;
    # the trainer must still checkpoint on the Bake's cancel instead of waiting for SIGKILL
    import signal

    from ssnrb.commands import _interruptible

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _interruptible()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
