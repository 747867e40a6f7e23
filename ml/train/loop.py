"""The one training loop behind ``train`` (B) and ``train-renderer`` (R), and what it is built from.

A trainer builds its data, model, optimizer and a ``TrainingTask`` (the step's loss and
the validation), then calls ``run_loop``: learning rate for the step, loss, backward,
optimizer step, log, validation and checkpoint at their cadence, the step or time budget,
Ctrl-C (a resumable checkpoint), progress bar. Its settings (``LoopSettings`` and the
trainer's subclass) are saved in every checkpoint as ``train`` and restored on resume, so
a resumed curve continues as if never interrupted; only the budget may change.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch

from ...errors import SsnrbError
from ...formats import contract
from ...vocabulary import LR_SCHEDULES
from ..models import losses
from . import distributed




@lru_cache(maxsize=4)
def _epoch_order(seed: int, epoch: int, count: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(count)


def batch_positions(seed: int, step: int, count: int, batch_size: int) -> list[int]:
    """The frames of step ``step``: one seeded permutation per epoch, walked in order."""
    positions = []
    for sample in range(step * batch_size, (step + 1) * batch_size):
        epoch, offset = divmod(sample, count)
        positions.append(int(_epoch_order(seed, epoch, count)[offset]))
    return positions


ONE_CYCLE_RISE, ONE_CYCLE_START, ONE_CYCLE_END = 0.3, 1 / 25, 1e-4  # torch's OneCycleLR defaults


def learning_rate(step: int, base: float, warmup: int, total_steps: int | None, schedule: str = "cosine") -> float:
    """The step's learning rate.

    cosine (the default): linear warm-up, then cosine decay to base/10 when the step budget is
    known, else constant. onecycle (Smith's one-cycle, as torch's OneCycleLR with its defaults):
    cosine rise from base/25 to ``base`` over the first 30 % of the steps, then cosine fall to
    base/25/1e4; it needs a step budget and ignores ``warmup``.
    """
    if schedule == "onecycle":
        peak_step, last_step = max(1.0, ONE_CYCLE_RISE * total_steps - 1), max(2.0, total_steps - 1.0)
        start, end = base * ONE_CYCLE_START, base * ONE_CYCLE_START * ONE_CYCLE_END
        if step <= peak_step:
            low, high, progress = start, base, step / peak_step
        else:
            low, high, progress = base, end, (step - peak_step) / max(1.0, last_step - peak_step)
        return high + (low - high) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    if step < warmup:
        return base * (step + 1) / warmup
    if total_steps is None or total_steps <= warmup:
        return base
    progress = min(1.0, (step - warmup) / (total_steps - warmup))
    return base * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def rng_state() -> dict:
    """Torch (and CUDA) and numpy global generator states as JSON (hex strings keep the config readable)."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state().numpy().tobytes().hex(),
             "numpy": {"kind": kind, "keys": keys.astype("<u4").tobytes().hex(), "position": int(position),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}
    if torch.cuda.is_available():
        state["cuda"] = [s.numpy().tobytes().hex() for s in torch.cuda.get_rng_state_all()]
    return state


def _bytes_tensor(text: str) -> torch.Tensor:
    return torch.frombuffer(bytearray.fromhex(text), dtype=torch.uint8)


def restore_rng_state(state: dict | None) -> None:
    if not state:
        return
    torch.set_rng_state(_bytes_tensor(state["torch"]))
    saved = state["numpy"]
    keys = np.frombuffer(bytes.fromhex(saved["keys"]), dtype="<u4").astype(np.uint32)
    np.random.set_state((saved["kind"], keys, saved["position"], saved["has_gauss"], saved["cached_gaussian"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([_bytes_tensor(s) for s in state["cuda"]])


class JsonLog:
    def __init__(self, path: Path, keep_until_step: int | None):
        self.path = path
        kept = []
        if keep_until_step is not None and path.is_file():  # resume: drop what came after the checkpoint
            for line in path.read_text(encoding="utf-8").splitlines():
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by the interruption
                if entry.get("step", 0) <= keep_until_step:
                    kept.append(line)
        contract.atomic_write_text(path, "".join(line + "\n" for line in kept))
        self.handle = open(path, "a", encoding="utf-8")

    def write(self, entry: dict) -> None:
        self.handle.write(json.dumps(entry) + "\n")
        self.handle.flush()

    def close(self) -> None:
        self.handle.close()


class NoLog:
    """The log of ranks other than 0 under torchrun: rank 0 alone writes log.jsonl."""

    def write(self, entry: dict) -> None:
        pass

    def close(self) -> None:
        pass


def check_budget(steps, minutes, batch_size, lr, schedule: str = "cosine") -> None:
    """The training budget and optimiser settings every trainer takes (B's and R's)."""
    if schedule not in LR_SCHEDULES:
        raise SsnrbError(f"unknown learning-rate schedule {schedule!r}; choose one of {', '.join(LR_SCHEDULES)}")
    if schedule == "onecycle" and steps is None:
        raise SsnrbError("the onecycle schedule needs a step budget (--steps), not a time budget")
    if steps is not None and minutes is not None:
        raise SsnrbError("give either a step budget or a time budget, not both")
    if steps is not None and steps < 1:
        raise SsnrbError(f"steps must be a positive integer, got {steps}")
    if minutes is not None and not minutes > 0:
        raise SsnrbError(f"minutes must be positive, got {minutes}")
    if batch_size < 1:
        raise SsnrbError(f"batch size must be positive, got {batch_size}")
    if not (lr > 0 and math.isfinite(lr)):
        raise SsnrbError(f"learning rate must be a positive number, got {lr}")




# -- settings ----------------------------------------------------------------------------------

DEFAULT_STEPS = 2000


@dataclass
class LoopSettings:
    """What defines a training curve; saved in the checkpoint as ``train`` and restored on resume."""

    seed: int = 0
    steps: int | None = None
    minutes: float | None = None
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    schedule: str = "cosine"  # learning_rate()'s names; bench/results/training_speed.md measures both

    # values for keys a run saved before the key existed (they reproduce that run's curve)
    SAVED_BEFORE = {}

    def check(self) -> None:
        check_budget(self.steps, self.minutes, self.batch_size, self.lr, self.schedule)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def with_budget(self, steps: int | None, minutes: float | None) -> "LoopSettings":
        """The same curve with a new budget; no budget given keeps the saved one (or DEFAULT_STEPS)."""
        if steps is None and minutes is None:
            steps, minutes = self.steps, self.minutes
        if steps is None and minutes is None:
            steps = DEFAULT_STEPS
        budgeted = dataclasses.replace(self, steps=steps, minutes=minutes)
        budgeted.check()  # e.g. a onecycle run resumed with a time budget
        return budgeted

    @classmethod
    def restored(cls, saved: dict) -> "LoopSettings":
        """The settings a checkpoint saved; keys it lacks take ``SAVED_BEFORE`` (else the default)."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {name: cls.SAVED_BEFORE[name] for name in names if name in cls.SAVED_BEFORE}
        values.update({k: v for k, v in saved.items() if k in names})
        return cls(**values)


@dataclass
class Cadence:
    """How often the loop logs, validates and checkpoints (not part of the curve, not saved)."""

    val_every: int = 200
    checkpoint_every: int = 500
    log_every: int = 10
    keep_checkpoints: int = 3


# -- the loop ----------------------------------------------------------------------------------

class TrainingTask(Protocol):
    """What a trainer gives the loop: the loss of one step, and the validation (None without a val split)."""

    def loss(self, step: int) -> tuple[torch.Tensor, dict[str, float]]: ...

    def validate(self) -> dict | None: ...


@dataclass
class LoopResult:
    step: int
    train_loss: float | None
    val: dict | None
    checkpoint: Path
    seconds: float
    stopped: str | None = None  # why the run ended before its budget (stop_when's reason), else None


def run_loop(task: TrainingTask, model: torch.nn.Module, optimizer: torch.optim.Optimizer, settings: LoopSettings,
             cadence: Cadence, step: int, save: Callable[[int], Path], log, description: str,
             last_saved: Path | None = None, progress: bool = True,
             launch: distributed.Launch = distributed.SINGLE_PROCESS,
             device: torch.device | None = None, stop_when=None) -> LoopResult:
    """Train ``model`` from ``step`` until the budget of ``settings`` is spent; see the module docstring.

    ``stop_when(step, val)`` -> a reason (str) to end the run at that validation, or None to go on: rank 0's
    answer holds on every rank; the run then ends with a checkpoint, resumable like one whose budget ran out.

    ``save(step)`` writes a checkpoint and returns its path (on rank 0; the others return the
    name). Under torchrun ``task.loss`` runs with masked means counted over every rank
    (ml/models/losses.py), so each rank's loss is its share of the global batch's mean:
    the logged loss is their sum and the gradient, which DDP averages, is scaled back by
    the world size, so a 2-process run follows the 1-process curve.
    """
    first_step, start = step, time.monotonic()
    deadline = None if settings.minutes is None else start + settings.minutes * 60.0
    total = settings.steps
    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, disable=not (progress and launch.is_main), unit="step",
               dynamic_ncols=True, desc=description)

    def budget_spent() -> bool:
        spent = (total is not None and step >= total) or (deadline is not None and time.monotonic() >= deadline)
        # a time budget runs out at slightly different moments on each rank: all follow rank 0
        return distributed.agree(launch, spent, device) if deadline is not None else spent

    last_loss, last_val, last_checkpoint, stopped = None, None, None, None
    finished = budget_spent()
    try:
        while not finished:
            lr_now = learning_rate(step, settings.lr, settings.warmup_steps, total, settings.schedule)
            for group in optimizer.param_groups:
                group["lr"] = lr_now
            if launch.distributed:
                with losses.counts_summed_by(lambda count: distributed.sum_over_ranks(launch, count)):
                    loss, parts = task.loss(step)
                loss_value, parts = distributed.summed_loss(launch, float(loss.detach()), parts, device)
                backward_loss = loss * launch.world_size  # DDP averages the ranks' gradients
            else:
                loss, parts = task.loss(step)
                loss_value, backward_loss = float(loss.detach()), loss
            if not math.isfinite(loss_value):
                raise SsnrbError(f"the loss became {loss_value} at step {step + 1}; lower --lr (now {settings.lr})")
            optimizer.zero_grad(set_to_none=True)
            backward_loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            step += 1
            last_loss = loss_value

            finished = budget_spent()
            if step % cadence.log_every == 0 or finished or step == first_step + 1:
                log.write({"split": "train", "step": step, "loss": last_loss, **parts, "lr": lr_now,
                           "seconds": round(time.monotonic() - start, 3)})
            if progress:
                bar.update(1)
                postfix = {"loss": f"{last_loss:.4f}"}
                if deadline is not None:
                    postfix["left"] = f"{max(0.0, deadline - time.monotonic()) / 60:.1f} min"
                bar.set_postfix(postfix)
            if step % cadence.val_every == 0 or finished:
                reason = None
                if launch.is_main:
                    values = task.validate()
                    if values is not None:
                        last_val = values
                        log.write({"split": "val", "step": step, **last_val})
                        reason = stop_when(step, values) if stop_when is not None else None
                if stop_when is not None and not finished and distributed.agree(launch, reason is not None, device):
                    finished, stopped = True, reason or "stopped on rank 0"
                    log.write({"split": "stop", "step": step, "reason": stopped})
            if step % cadence.checkpoint_every == 0 or finished:
                last_checkpoint = save(step)
    except KeyboardInterrupt:  # Ctrl-C: keep the work done so far, resumable
        if step > first_step:
            last_checkpoint = save(step)
        raise
    finally:
        bar.close()
        log.close()
    if last_checkpoint is None:  # nothing left to do: the budget was already spent
        last_checkpoint = last_saved if step == first_step and last_saved is not None else save(step)
    return LoopResult(step=step, train_loss=last_loss, val=last_val, checkpoint=last_checkpoint,
                      seconds=round(time.monotonic() - start, 2), stopped=stopped)


def optimizer_for(model: torch.nn.Module, settings: LoopSettings, device, saved: dict | None = None,
                  optimizer_state: dict | None = None) -> torch.optim.AdamW:
    """The model on its device in training mode and its AdamW; on resume the saved moments and RNG states."""
    model.to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    if saved is not None:
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
        restore_rng_state(saved["rng"])
    return optimizer


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


def dataset_info(manifest: dict, dataset_dir) -> dict:
    """What a run records of its dataset (the preview and evaluate check it; the path is absolute)."""
    return {"schema_version": contract.SCHEMA_VERSION, "content_hash": manifest["scene"].get("content_hash"),
            "bounds": manifest["bounds"], "glass": [g["id"] for g in manifest["glass"]],
            "resolution": manifest["settings"]["resolution"],
            "texture_scale": manifest["settings"]["texture_scale"],
            "path": str(Path(dataset_dir).resolve())}
