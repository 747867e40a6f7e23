"""Training B, read top to bottom: data, model, optimizer, then one loop.

    python -m ssnrb train DATASET --method ssnrb --size s --steps 2000 --out RUN

The loop: learning rate for this step, the step's batch (a pure function of seed and
step, so a resumed run sees the same frames), forward, loss, backward, optimizer step,
log; every ``val_every`` steps the 'val' split's metrics, every ``checkpoint_every``
steps (and at the end) a checkpoint. ``resume`` restores weights, optimizer moments,
RNG states and the step, and cuts the log back to that step, so the curve continues as
if never interrupted. Metrics go to RUN/log.jsonl, one JSON object per line. Under
``torchrun`` the same loop trains data-parallel, rank 0 writing (ml/distributed.py).
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from ..errors import SsnrbError
from ..formats.run_folder import LOG_NAME, read_log  # noqa: F401 (read_log re-exported; the Bake reads the log without torch)
from . import contract, distributed
from .checkpoint import checkpoint_stem, list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint
from .dataset import RefractionFrames
from .crops import crop_batch
from .losses import NDC_WEIGHT, default_world_weight, generator_loss, supervised_mask
from .metrics import evaluate_split
from .models import (DEFAULT_SSNRB_BASE, METHODS, POSITION_METHODS, SIZES, TEXTURE_METHODS, GeneratorConfig,
                     RBufferGenerator, parameter_count)
from .models import build_generator
from .peer import auxiliary_loss

DEFAULT_STEPS = 2000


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


class NoLog:
    """The log of ranks other than 0 under torchrun: rank 0 alone writes log.jsonl."""

    def write(self, entry: dict) -> None:
        pass

    def close(self) -> None:
        pass


def check_budget(steps, minutes, batch_size, lr) -> None:
    """The training budget and optimiser settings every trainer takes (B's and R's)."""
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


def _check_inputs(method, size, steps, minutes, batch_size, lr):
    if method not in METHODS:
        raise SsnrbError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if size not in SIZES and size != "auto":
        raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)} or auto")
    check_budget(steps, minutes, batch_size, lr)


def _check_supervision(frames: RefractionFrames) -> None:
    pixels = sum(float(supervised_mask(frames.batch([i])).sum()) for i in range(len(frames)))
    if pixels == 0:
        raise SsnrbError(f"{frames.dataset_dir}: no training frame has a glass pixel with a valid refraction "
                         f"target; check that the glass is in view of the camera and re-export")


# -- the training run ----------------------------------------------------------------------

def _in_process_group(train_function):
    """Under torchrun, hold the job's process group for the whole run and leave it also on errors and Ctrl-C."""
    @functools.wraps(train_function)
    def run(*args, **kwargs):
        launch = distributed.launch_from_environment()
        if not launch.distributed:
            return train_function(*args, **kwargs)
        arguments = inspect.signature(train_function).bind(*args, **kwargs)
        arguments.apply_defaults()
        device = distributed.device_for(launch, resolve_device(arguments.arguments["device"]))
        with distributed.process_group(launch, device):
            return train_function(*args, **kwargs)
    return run


@_in_process_group
def train(dataset_dir, method: str = "ssnrb", size: str = "s", steps: int | None = None,
          minutes: float | None = None, out_dir="run", resume: bool = False, device: str = "auto", seed: int = 0,
          batch_size: int = 4, lr: float = 1e-3, weight_decay: float = 1e-4, tv_weight: float = 0.01,
          world_weight: float | None = None, ndc_weight: float = NDC_WEIGHT, base: str = DEFAULT_SSNRB_BASE,
          warmup_steps: int = 50, val_every: int = 200, checkpoint_every: int = 500, log_every: int = 10,
          keep_checkpoints: int = 3, progress: bool = True, cache: bool = True, crop: int | None = None,
          architecture: str = "glassnet") -> dict:
    """Train B on DATASET's 'train' split; returns a summary dict. See the module docstring.

    ``size="auto"`` trains the size ladder of ml/sizing.py and keeps the smallest good rung.
    ``world_weight``/``ndc_weight`` weigh ssnrb's two data terms and ``base`` is ssnrb's
    offset base (losses.py, models.py say why the defaults are what they are); world_weight
    None is the method's default (losses.default_world_weight). ``crop`` N trains on N x N
    crops around glass pixels (ml/crops.py); validation stays on full frames.
    """
    _check_inputs(method, size, steps, minutes, batch_size, lr)
    world_weight = default_world_weight(method) if world_weight is None else world_weight
    if crop is not None and crop < 4:
        raise SsnrbError(f"crop must be at least 4 pixels, got {crop}")
    launch = distributed.launch_from_environment()
    if size == "auto":
        if launch.distributed:
            raise SsnrbError("--size auto trains its ladder in one process; pick a size (xs, s, m, ...) to train "
                             "with torchrun, or run --size auto without torchrun")
        from .sizing import train_auto

        return train_auto(dataset_dir, method=method, steps=steps, minutes=minutes, out_dir=out_dir, resume=resume,
                          progress=progress, device=device, seed=seed, batch_size=batch_size, lr=lr,
                          weight_decay=weight_decay, tv_weight=tv_weight, world_weight=world_weight,
                          ndc_weight=ndc_weight, base=base, warmup_steps=warmup_steps, val_every=val_every,
                          checkpoint_every=checkpoint_every, log_every=log_every,
                          keep_checkpoints=keep_checkpoints, cache=cache, architecture=architecture)
    out_dir = Path(out_dir)
    device = distributed.device_for(launch, resolve_device(device))
    existing = list_checkpoints(out_dir)
    if existing and not resume:
        raise SsnrbError(f"{out_dir} already holds checkpoints; pass --resume to continue it or choose another --out")

    # data (under torchrun the first process per machine writes the dataset's array cache, the others then read it)
    if launch.local_rank != 0:
        distributed.barrier(launch)
    manifest = contract.read_manifest(dataset_dir)
    train_frames = RefractionFrames(dataset_dir, "train", cache=cache, manifest=manifest)
    val_frames = (RefractionFrames(dataset_dir, "val", cache=cache, manifest=manifest)
                  if contract.frames_of_split(manifest, "val") else None)
    if launch.local_rank == 0:
        distributed.barrier(launch)
    _check_supervision(train_frames)
    if method in TEXTURE_METHODS:
        train_frames.object_textures()  # fail now, not at the first validation, when textures are missing
    dataset_info = {"schema_version": contract.SCHEMA_VERSION, "content_hash": manifest["scene"].get("content_hash"),
                    "bounds": manifest["bounds"], "glass": [g["id"] for g in manifest["glass"]],
                    "resolution": manifest["settings"]["resolution"],
                    "texture_scale": manifest["settings"]["texture_scale"],
                    "path": str(Path(dataset_dir).resolve())}  # absolute: the preview reads it from any folder

    # model and optimizer, fresh or resumed
    step, saved = 0, None
    if existing:
        model, saved, optimizer_state = load_checkpoint(existing[-1], method=method, size=size,
                                                        dataset_hash=dataset_info["content_hash"])
        if model.config.architecture != architecture:  # the peer (ml/peer.py) or GlassNet's layout
            raise SsnrbError(f"{existing[-1]}: a {model.config.architecture} run, not {architecture}; resume it with "
                             f"--architecture {model.config.architecture} or choose another --out")
        step = saved["step"]
        # A resumed run keeps its own settings (they define the curve); only the budget may change.
        settings = saved["train"]
        seed, batch_size, lr = settings["seed"], settings["batch_size"], settings["lr"]
        weight_decay, tv_weight, warmup_steps = settings["weight_decay"], settings["tv_weight"], settings["warmup_steps"]
        # runs from before the NDC term trained on world L1 alone
        world_weight, ndc_weight = settings.get("world_weight", 1.0), settings.get("ndc_weight", 0.0)
        crop = settings.get("crop")
        if steps is None and minutes is None:
            steps, minutes = settings["steps"], settings["minutes"]
    else:
        if resume and launch.is_main:
            print(f"no checkpoint in {out_dir}: starting from step 0")
        torch.manual_seed(seed)
        np.random.seed(seed)
        config = GeneratorConfig.for_size(method, size, num_objects=train_frames.num_objects,
                                          bounds=manifest["bounds"], base=base if method in POSITION_METHODS else "none",
                                          architecture=architecture)
        model, optimizer_state = build_generator(config), None
    if steps is None and minutes is None:
        steps = DEFAULT_STEPS
    distributed.check_batch_size(launch, batch_size)
    model.to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    if saved is not None:
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
        restore_rng_state(saved["rng"])
    # `network` runs the steps (DDP under torchrun: it averages the gradients); `model` is the network
    # itself, which checkpoints (no "module." prefix) and validation use. Wrapping is a collective, so
    # no rank writes below before every rank has read the run folder above.
    network = distributed.wrap_model(launch, model, device)
    if launch.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    log = JsonLog(out_dir / LOG_NAME, keep_until_step=step if existing else None) if launch.is_main else NoLog()

    run_config = {"dataset": dataset_info,
                  "train": {"seed": seed, "steps": steps, "minutes": minutes, "batch_size": batch_size, "lr": lr,
                            "weight_decay": weight_decay, "tv_weight": tv_weight, "warmup_steps": warmup_steps,
                            "world_weight": world_weight, "ndc_weight": ndc_weight, "crop": crop}}
    first_step, start = step, time.monotonic()
    deadline = None if minutes is None else start + minutes * 60.0
    total = steps
    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, disable=not (progress and launch.is_main), unit="step", dynamic_ncols=True,
               desc=f"train {method}/{size} ({parameter_count(model) / 1e6:.2f} M params, {device.type})")

    def checkpoint() -> Path:
        if not launch.is_main:  # rank 0 writes it; the others know its name
            return out_dir / f"{checkpoint_stem(step)}.json"
        path = save_checkpoint(out_dir, model, optimizer, step, run_config, rng_state())
        prune_checkpoints(out_dir, keep_checkpoints)
        return path

    def budget_spent() -> bool:
        spent = (total is not None and step >= total) or (deadline is not None and time.monotonic() >= deadline)
        # a time budget runs out at slightly different moments on each rank: all follow rank 0
        return distributed.agree(launch, spent, device) if deadline is not None else spent

    last_loss, last_val, last_checkpoint = None, None, None
    finished = budget_spent()
    try:
        while not finished:
            lr_now = learning_rate(step, lr, warmup_steps, total)
            for group in optimizer.param_groups:
                group["lr"] = lr_now
            # under torchrun each rank takes its share of the global batch (ml/distributed.py; its crops
            # are drawn per share, so they differ from a one-process run's)
            positions = distributed.rank_share(launch, batch_positions(seed, step, len(train_frames), batch_size))
            batch = train_frames.batch(positions)
            if crop is not None:
                batch = crop_batch(batch, crop, seed, step)
            batch = to_device(batch, device)
            with autocast_for(device):
                output = network(batch["opaque"], batch["glass"])
            loss, parts = generator_loss(method, output, batch, train_frames.bounds, tv_weight,
                                         world_weight=world_weight, ndc_weight=ndc_weight)
            extra, extra_parts = auxiliary_loss(model, batch, train_frames.bounds)  # the peer's third decoder
            loss, parts = loss + extra, {**parts, **extra_parts}
            loss_value = float(loss.detach())
            if launch.distributed:  # log (and check, on every rank alike) the mean of the ranks' losses
                loss_value, parts = distributed.mean_loss_over_ranks(launch, loss_value, parts, device)
            if not math.isfinite(loss_value):
                raise SsnrbError(f"the loss became {loss_value} at step {step + 1}; lower --lr (now {lr})")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            step += 1
            last_loss = loss_value

            finished = budget_spent()
            if step % log_every == 0 or finished or step == first_step + 1:
                log.write({"split": "train", "step": step, "loss": last_loss, **parts, "lr": lr_now,
                           "seconds": round(time.monotonic() - start, 3)})
            if progress:
                bar.update(1)
                postfix = {"loss": f"{last_loss:.4f}"}
                if deadline is not None:
                    postfix["left"] = f"{max(0.0, deadline - time.monotonic()) / 60:.1f} min"
                bar.set_postfix(postfix)
            if val_frames is not None and launch.is_main and (step % val_every == 0 or finished):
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
                    batch_size=args.batch_size, lr=args.lr, crop=getattr(args, "crop", None),
                    world_weight=getattr(args, "world_weight", None),
                    architecture=getattr(args, "architecture", "glassnet"))
    if not distributed.launch_from_environment().is_main:
        return 0  # under torchrun rank 0 reports the run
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
