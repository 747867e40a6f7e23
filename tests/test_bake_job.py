"""The trainer child process: progress, cancel within seconds, resume, errors surfaced."""

import json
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
    started = time.time()
    status = job.cancel(grace_seconds=10)
    assert status.state == "cancelled"
    assert time.time() - started < 10, "cancel must stop the trainer within seconds"
    stopped_at = max(_steps_logged(run))
    from ssnrb.ml.models.checkpoint import list_checkpoints

    assert list_checkpoints(run), "the trainer checkpoints when it is interrupted"

    resumed = _train_job(dataset, run, steps=stopped_at + 20)
    assert "--resume" in resumed.steps[0].command
    resumed.start()
    assert resumed.wait(poll_seconds=0.2).state == "done", resumed.status.message
    steps = _steps_logged(run)
    assert max(steps) == stopped_at + 20 and steps == sorted(steps), "resume continues the same curve"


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
