"""Training B, read top to bottom: data, model, optimizer, then one loop.

    python -m ssnrb train DATASET --method ssnrb --size s --steps 2000 --out RUN

The loop: learning rate for this step, the step's batch (a pure function of seed and
step, so a resumed run sees the same frames), forward, loss, backward, optimizer step,
log; every ``val_every`` steps the 'val' split's metrics, every ``checkpoint_every``
steps (and at the end) a checkpoint. ``resume`` restores weights, optimizer moments,
RNG states and the step, and cuts the log back to that step, so the curve continues as
if never interrupted. Metrics go to RUN/log.jsonl, one JSON object per line.
"""

from __future__ import annotations

import json
import math
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from ..errors import SsnrbError
from . import contract
from .checkpoint import list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint
from .dataset import RefractionFrames
from .losses import NDC_WEIGHT, WORLD_WEIGHT, generator_loss, supervised_mask
from .metrics import evaluate_split
from .models import DEFAULT_SSNRB_BASE, METHODS, SIZES, GeneratorConfig, RBufferGenerator, parameter_count

DEFAULT_STEPS = 2000
LOG_NAME = "log.jsonl"


# -- small pieces the loop uses ------------------------------------------------------------

def resolve_device(name: str) -> torch.device:
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise SsnrbError(f"unknown device {name!r}; use auto, cpu, cuda, cuda:N or mps")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SsnrbError(f"--device {name}: this torch has no CUDA device (torch {torch.__version__}); use --device cpu")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise SsnrbError(f"--device {name}: MPS is not available here; use --device cpu")
    return device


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


def learning_rate(step: int, base: float, warmup: int, total_steps: int | None) -> float:
    """Linear warm-up, then cosine decay to base/10 when the step budget is known, else constant."""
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


def autocast_for(device: torch.device):
    # bfloat16 needs no loss scaling; GPUs without it train in float32.
    enabled = device.type == "cuda" and torch.cuda.is_bf16_supported()
    return torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=enabled) if enabled \
        else torch.autocast(device_type="cpu", enabled=False)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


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


def read_log(run_dir) -> list[dict]:
    path = Path(run_dir) / LOG_NAME
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def _check_inputs(method, size, steps, minutes, batch_size, lr):
    if method not in METHODS:
        raise SsnrbError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if size not in SIZES and size != "auto":
        raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)} or auto")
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


def _check_supervision(frames: RefractionFrames) -> None:
    pixels = sum(float(supervised_mask(frames.batch([i])).sum()) for i in range(len(frames)))
    if pixels == 0:
        raise SsnrbError(f"{frames.dataset_dir}: no training frame has a glass pixel with a valid refraction "
                         f"target; check that the glass is in view of the camera and re-export")


# -- the training run ----------------------------------------------------------------------

def train(dataset_dir, method: str = "ssnrb", size: str = "s", steps: int | None = None,
          minutes: float | None = None, out_dir="run", resume: bool = False, device: str = "auto", seed: int = 0,
          batch_size: int = 4, lr: float = 1e-3, weight_decay: float = 1e-4, tv_weight: float = 0.01,
          world_weight: float = WORLD_WEIGHT, ndc_weight: float = NDC_WEIGHT, base: str = DEFAULT_SSNRB_BASE,
          warmup_steps: int = 50, val_every: int = 200, checkpoint_every: int = 500, log_every: int = 10,
          keep_checkpoints: int = 3, progress: bool = True, cache: bool = True) -> dict:
    """Train B on DATASET's 'train' split; returns a summary dict. See the module docstring.

    ``size="auto"`` trains the size ladder of ml/sizing.py and keeps the smallest good rung.
    ``world_weight``/``ndc_weight`` weigh ssnrb's two data terms and ``base`` is ssnrb's
    offset base (losses.py, models.py say why the defaults are what they are).
    """
    _check_inputs(method, size, steps, minutes, batch_size, lr)
    if size == "auto":
        from .sizing import train_auto

        return train_auto(dataset_dir, method=method, steps=steps, minutes=minutes, out_dir=out_dir, resume=resume,
                          progress=progress, device=device, seed=seed, batch_size=batch_size, lr=lr,
                          weight_decay=weight_decay, tv_weight=tv_weight, world_weight=world_weight,
                          ndc_weight=ndc_weight, base=base, warmup_steps=warmup_steps, val_every=val_every,
                          checkpoint_every=checkpoint_every, log_every=log_every,
                          keep_checkpoints=keep_checkpoints, cache=cache)
    out_dir = Path(out_dir)
    device = resolve_device(device)
    existing = list_checkpoints(out_dir)
    if existing and not resume:
        raise SsnrbError(f"{out_dir} already holds checkpoints; pass --resume to continue it or choose another --out")

    # data
    manifest = contract.read_manifest(dataset_dir)
    train_frames = RefractionFrames(dataset_dir, "train", cache=cache, manifest=manifest)
    val_frames = (RefractionFrames(dataset_dir, "val", cache=cache, manifest=manifest)
                  if contract.frames_of_split(manifest, "val") else None)
    _check_supervision(train_frames)
    if method == "uv":
        train_frames.object_textures()  # fail now, not at the first validation, when textures are missing
    dataset_info = {"schema_version": contract.SCHEMA_VERSION, "content_hash": manifest["scene"].get("content_hash"),
                    "bounds": manifest["bounds"], "glass": [g["id"] for g in manifest["glass"]],
                    "resolution": manifest["settings"]["resolution"],
                    "texture_scale": manifest["settings"]["texture_scale"], "path": str(dataset_dir)}

    # model and optimizer, fresh or resumed
    step, saved = 0, None
    if existing:
        model, saved, optimizer_state = load_checkpoint(existing[-1], method=method, size=size,
                                                        dataset_hash=dataset_info["content_hash"])
        step = saved["step"]
        # A resumed run keeps its own settings (they define the curve); only the budget may change.
        settings = saved["train"]
        seed, batch_size, lr = settings["seed"], settings["batch_size"], settings["lr"]
        weight_decay, tv_weight, warmup_steps = settings["weight_decay"], settings["tv_weight"], settings["warmup_steps"]
        # runs from before the NDC term trained on world L1 alone
        world_weight, ndc_weight = settings.get("world_weight", 1.0), settings.get("ndc_weight", 0.0)
        if steps is None and minutes is None:
            steps, minutes = settings["steps"], settings["minutes"]
    else:
        if resume:
            print(f"no checkpoint in {out_dir}: starting from step 0")
        torch.manual_seed(seed)
        np.random.seed(seed)
        config = GeneratorConfig.for_size(method, size, num_objects=train_frames.num_objects,
                                          bounds=manifest["bounds"], base=base if method == "ssnrb" else "none")
        model, optimizer_state = RBufferGenerator(config), None
    if steps is None and minutes is None:
        steps = DEFAULT_STEPS
    model.to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    if saved is not None:
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
        restore_rng_state(saved["rng"])
    out_dir.mkdir(parents=True, exist_ok=True)
    log = JsonLog(out_dir / LOG_NAME, keep_until_step=step if existing else None)

    run_config = {"dataset": dataset_info,
                  "train": {"seed": seed, "steps": steps, "minutes": minutes, "batch_size": batch_size, "lr": lr,
                            "weight_decay": weight_decay, "tv_weight": tv_weight, "warmup_steps": warmup_steps,
                            "world_weight": world_weight, "ndc_weight": ndc_weight}}
    first_step, start = step, time.monotonic()
    deadline = None if minutes is None else start + minutes * 60.0
    total = steps
    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, disable=not progress, unit="step", dynamic_ncols=True,
               desc=f"train {method}/{size} ({parameter_count(model) / 1e6:.2f} M params, {device.type})")

    def checkpoint() -> Path:
        path = save_checkpoint(out_dir, model, optimizer, step, run_config, rng_state())
        prune_checkpoints(out_dir, keep_checkpoints)
        return path

    last_loss, last_val, last_checkpoint = None, None, None
    try:
        while (total is None or step < total) and (deadline is None or time.monotonic() < deadline):
            lr_now = learning_rate(step, lr, warmup_steps, total)
            for group in optimizer.param_groups:
                group["lr"] = lr_now
            batch = to_device(train_frames.batch(batch_positions(seed, step, len(train_frames), batch_size)), device)
            with autocast_for(device):
                output = model(batch["opaque"], batch["glass"])
            loss, parts = generator_loss(method, output, batch, train_frames.bounds, tv_weight,
                                         world_weight=world_weight, ndc_weight=ndc_weight)
            if not torch.isfinite(loss):
                raise SsnrbError(f"the loss became {float(loss)} at step {step + 1}; lower --lr (now {lr})")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            step += 1
            last_loss = float(loss.detach())

            finished = (total is not None and step >= total) or (deadline is not None and time.monotonic() >= deadline)
            if step % log_every == 0 or finished or step == first_step + 1:
                log.write({"split": "train", "step": step, "loss": last_loss, **parts, "lr": lr_now,
                           "seconds": round(time.monotonic() - start, 3)})
            if progress:
                bar.update(1)
                postfix = {"loss": f"{last_loss:.4f}"}
                if deadline is not None:
                    postfix["left"] = f"{max(0.0, deadline - time.monotonic()) / 60:.1f} min"
                bar.set_postfix(postfix)
            if val_frames is not None and (step % val_every == 0 or finished):
                last_val = evaluate_split(model, val_frames, batch_size, device, loss_tv_weight=tv_weight)
                log.write({"split": "val", "step": step, **last_val})
            if step % checkpoint_every == 0 or finished:
                last_checkpoint = checkpoint()
    except KeyboardInterrupt:  # Ctrl-C: keep the work done so far, resumable
        if step > first_step:
            last_checkpoint = checkpoint()
        raise
    finally:
        bar.close()
        log.close()
    if last_checkpoint is None:  # nothing left to do: the budget was already spent
        last_checkpoint = existing[-1] if step == first_step and existing else checkpoint()
    return {"step": step, "train_loss": last_loss, "val": last_val, "checkpoint": str(last_checkpoint),
            "log": str(out_dir / LOG_NAME), "parameters": parameter_count(model), "device": str(device),
            "method": method, "size": size, "seconds": round(time.monotonic() - start, 2)}


def run_train_command(args) -> int:
    """The CLI's ``train`` verb (``python -m ssnrb train`` and ``blender -c ssnrb train``)."""
    summary = train(args.dataset, method=args.method, size=args.size, steps=args.steps, minutes=args.minutes,
                    out_dir=args.out, resume=args.resume, device=args.device, seed=args.seed,
                    batch_size=args.batch_size, lr=args.lr)
    val = summary["val"] or {}
    described = ", ".join(f"{k} {v:.5f}" for k, v in val.items() if isinstance(v, float))
    loss = summary["train_loss"]
    print(f"trained {summary['method']}/{summary['size']} ({summary['parameters']:,} parameters) to step "
          f"{summary['step']} on {summary['device']} in {summary['seconds']:.0f} s"
          + (f"; last train loss {loss:.5f}" if loss is not None else "; nothing left to train")
          + (f"; val: {described}" if described else ""))
    if "ladder" in summary:
        ladder = summary["ladder"]
        for rung in ladder["rungs"]:
            print(f"  {'*' if rung['chosen'] else ' '} {rung['size']:>2}: val R.L1 {rung['val_r_l1']:.5f} "
                  f"({rung['vs_best']:+.1%} vs best), {rung['parameters']:,} parameters, "
                  f"{rung['flops'] / 1e9:.2f} GFLOP, {rung['ms_per_frame']:.1f} ms/frame")
        print(f"size auto chose {ladder['chosen']} (smallest within {ladder['tolerance']:.0%} of the best val R.L1); "
              f"ladder: {Path(args.out) / 'ladder.json'}")
    print(f"checkpoint: {summary['checkpoint']}\nlog: {summary['log']}")
    return 0
