"""SIGKILL the trainer at random moments, re-run with resume: same final weights and metrics."""

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)

from ssnrb.ml.models.checkpoint import list_checkpoints

STEPS = 60
DRIVER = """
import sys
from ssnrb.ml.train.train_generator import train
train(sys.argv[1], method="ssnrb", size="xs", steps={steps}, out_dir=sys.argv[2], resume=sys.argv[3] == "1",
      device="cpu", seed=3, batch_size=2, val_every=20, checkpoint_every=10, log_every=5, progress=False,
      cache=False)
"""


def _launch(dataset, run, resume):
    return subprocess.Popen([sys.executable, "-c", DRIVER.format(steps=STEPS), str(dataset), str(run),
                             "1" if resume else "0"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _logged_step(run) -> int:
    try:
        lines = (run / "log.jsonl").read_text().splitlines()
    except OSError:
        return 0
    steps = [json.loads(line).get("step", 0) for line in lines if line.strip().endswith("}")]
    return max(steps, default=0)


def _final(run):
    from safetensors.numpy import load_file

    last = list_checkpoints(run)[-1]
    config = json.loads(last.read_text())
    weights = load_file(run / config["files"]["weights"]["name"])
    val = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()
           if json.loads(line).get("split") == "val"]
    return config["step"], weights, val[-1]


@pytest.mark.parametrize("seed", [1, 2])
def test_killed_training_resumes_to_the_same_result(synthetic_dataset, tmp_path, seed):  # noqa: F811
    reference = tmp_path / "reference"
    proc = _launch(synthetic_dataset, reference, resume=False)
    assert proc.wait(timeout=600) == 0, proc.stderr.read().decode()[-2000:]

    rng = random.Random(seed)
    run = tmp_path / "killed"
    kills, resume = 0, False
    for kill_at in sorted(rng.sample(range(12, STEPS - 8), 2)):
        proc = _launch(synthetic_dataset, run, resume)
        deadline = time.time() + 300
        while time.time() < deadline and _logged_step(run) < kill_at and proc.poll() is None:
            time.sleep(0.01)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            kills += 1
        proc.wait()
        resume = bool(list_checkpoints(run))
    proc = _launch(synthetic_dataset, run, resume)
    assert proc.wait(timeout=600) == 0, proc.stderr.read().decode()[-2000:]
    assert kills >= 1

    step_a, weights_a, val_a = _final(reference)
    step_b, weights_b, val_b = _final(run)
    assert step_a == step_b == STEPS
    largest = max(float(np.abs(weights_a[k] - weights_b[k]).max()) for k in weights_a)
    assert largest <= 1e-6, f"weights differ by {largest}"
    for key, value in val_a.items():
        if isinstance(value, float):
            assert abs(value - val_b[key]) <= 1e-6 * max(1.0, abs(value)), key
