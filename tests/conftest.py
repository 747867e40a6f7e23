import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def blender45_python() -> str:
    """The bpy 4.5 LTS interpreter (bpy and numpy only) that ./run tests builds as .venv-blender45.

    SSNRB_BLENDER45_PYTHON (which ./run tests sets after building .venv-blender45: there a missing
    interpreter fails the test), else the checkout's .venv-blender45; only pytest called without ./run
    on a machine that lacks it skips, naming the interpreter and how to build it.
    """
    named = os.environ.get("SSNRB_BLENDER45_PYTHON")
    python = named or str(REPO / ".venv-blender45" / "bin" / "python")
    if not Path(python).is_file():
        if named:
            pytest.fail(f"SSNRB_BLENDER45_PYTHON={named} does not exist: ./run tests should have built it "
                        "(requirements-blender45.lock)")
        pytest.skip(f"no bpy 4.5 interpreter at {python}: `./run tests` builds .venv-blender45 "
                    "(requirements-blender45.lock)")
    return python


def run_python(code: str, env_extra: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run code in a fresh interpreter of this venv (for state that must be set before start-up)."""
    env = dict(os.environ)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=timeout, cwd=REPO)


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="module")
def one_torch_thread():
    """Two torch threads on two shared cores run many times slower than one."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
