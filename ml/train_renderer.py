"""Training the neural renderer R, read top to bottom: data, R-buffers, model, optimizer, one loop.

    python -m ssnrb train-renderer DATASET --generator B_RUN --rbuffer-source predicted --out R_RUN
    python -m ssnrb train-renderer DATASET --out GLASSNET_RUN            (no B: the glassnet baseline)

R is trained separately from B (paper §3.4): B is frozen, and its R-buffer texture of
every frame is computed once and held in memory. ``--rbuffer-source`` picks what R sees
in training:

- ``truth``: the method's own lookup applied to the ray-traced target (screen-space
  lookup at Proj(target.position) for ssnrb/screen, the object texture at target UV and
  index for uv), zero where the refracted path reached no opaque surface;
- ``predicted``: B's prediction, as at run time.

Validation always also feeds the *predicted* R-buffer (that is what evaluation and the
preview give R), so the two choices compare on the val split: ``val`` entries in the log
carry ``l1``/``ssim``/``t_l1``/``t_ssim`` with B's R-buffer and ``truth_*`` with the
ground-truth one.

The loss is L1 + DSSIM of display images (ml/renderer.renderer_loss; display space is
sRGB(x / (1 + x)), ml/image_metrics.display). The loop mirrors ml/train.py (and reuses its
seeded batch order, learning-rate schedule, RNG state and JSONL log): atomic safetensors
checkpoints with a JSON config that names the method, size, R-buffer source and the B
checkpoint (path, step, weights hash); ``resume`` continues the same curve.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..errors import SsnrbError
from . import contract
from ..formats.run_folder import LOG_NAME
from .checkpoint import list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint
from .dataset import RefractionFrames
from .exr import read_exr
from .image_metrics import display, masked_l1, masked_ssim, ssim
from .inference import model_bounds, rbuffer_from_output
from .losses import supervised_mask
from .metrics import reference_rbuffer
from .models import SIZES, TEXTURE_METHODS, parameter_count
from .renderer import NeuralRenderer, RendererConfig, renderer_arguments, renderer_loss
from .train import (JsonLog, autocast_for, batch_positions, check_budget, learning_rate, resolve_device,
                    restore_rng_state, rng_state, to_device)

DEFAULT_STEPS = 2000
RBUFFER_SOURCES = ("truth", "predicted")


# -- data ------------------------------------------------------------------------------------

def load_beauty(dataset_dir, index: int) -> np.ndarray:
    """(3,H,W) float32 linear HDR path-traced image of one frame."""
    path = contract.frame_dir(dataset_dir, index) / contract.BEAUTY_FILE
    if not path.is_file():
        raise SsnrbError(f"{path} not found: R learns from the path-traced beauty image; re-export the dataset "
                         f"without --no-beauty")
    channels = read_exr(path, contract.channel_names(contract.BEAUTY_GROUPS))
    beauty = np.stack([channels[f"beauty.{c}"] for c in contract.RGB]).astype(np.float32)
    if not np.isfinite(beauty).all():
        raise SsnrbError(f"{path}: the beauty image holds NaN or infinite values; re-render the frame")
    return beauty


def load_direct(dataset_dir, index: int) -> np.ndarray:
    path = contract.frame_dir(dataset_dir, index) / contract.GBUFFER_FILE
    channels = read_exr(path, [f"direct.{c}" for c in contract.RGB])
    return np.stack([channels[f"direct.{c}"] for c in contract.RGB]).astype(np.float32)


class RendererFrames:
    """One split for R: RefractionFrames (B's inputs and targets) plus beauty (and direct light).

    ``batch(positions)`` is RefractionFrames.batch with ``beauty`` (B,3,H,W) linear HDR and,
    with ``with_direct``, ``direct`` (B,3,H,W). Beauty images are held in memory.
    """

    def __init__(self, dataset_dir, split: str, cache: bool = True, manifest: dict | None = None,
                 with_direct: bool = False):
        self.frames = RefractionFrames(dataset_dir, split, cache=cache, manifest=manifest)
        self.dataset_dir = self.frames.dataset_dir
        self.manifest = self.frames.manifest
        self.split = split
        self.frame_indices = self.frames.frame_indices
        self.beauty = np.stack([load_beauty(dataset_dir, i) for i in self.frame_indices])
        self.direct = np.stack([load_direct(dataset_dir, i) for i in self.frame_indices]) if with_direct else None

    def __len__(self) -> int:
        return len(self.frames)

    def batch(self, positions) -> dict:
        out = self.frames.batch(positions)
        positions = np.asarray(positions, dtype=np.int64)
        out["beauty"] = torch.from_numpy(np.ascontiguousarray(self.beauty[positions]))
        if self.direct is not None:
            out["direct"] = torch.from_numpy(np.ascontiguousarray(self.direct[positions]))
        return out

    def object_textures(self) -> list:
        return self.frames.object_textures()


# -- R-buffers ---------------------------------------------------------------------------------

def load_generator_run(path) -> tuple[torch.nn.Module, dict]:
    """A frozen B and a description of it for R's config: {run, checkpoint, step, method, size, weights_sha256}."""
    model, config, _ = load_checkpoint(path, kind="generator")
    model.eval().requires_grad_(False)
    checkpoint = Path(config["_path"])
    info = {"run": str(checkpoint.parent), "checkpoint": str(checkpoint), "step": config["step"],
            "method": config["method"], "size": config["size"],
            "weights_sha256": config["files"]["weights"]["sha256"],
            "dataset_hash": (config.get("dataset") or {}).get("content_hash")}
    return model, info


def truth_rbuffer(method: str, batch: dict, object_textures: list | None, bounds=None) -> torch.Tensor:
    """The ground-truth R-buffer texture through the method's own lookup, 0 where no target exists."""
    return reference_rbuffer(method, batch, object_textures, bounds) * supervised_mask(batch)


def rbuffer_textures(method: str, source: str, frames: RendererFrames, generator=None,
                     device: torch.device | str = "cpu", batch_size: int = 8) -> torch.Tensor | None:
    """Every frame's R-buffer texture (N,3,H,W) on the CPU, computed once; None for glassnet.

    source "truth" needs only the method; "predicted" runs the frozen generator B.
    """
    if method == "glassnet":
        return None
    if source not in RBUFFER_SOURCES:
        raise SsnrbError(f"unknown R-buffer source {source!r}; choose one of {', '.join(RBUFFER_SOURCES)}")
    if source == "predicted" and generator is None:
        raise SsnrbError("the predicted R-buffer source needs a trained generator B (--generator RUN)")
    textures = [t.to(device) for t in frames.object_textures()] if method in TEXTURE_METHODS else None
    bounds = model_bounds(generator) if generator is not None else None
    out = []
    with torch.inference_mode():
        for start in range(0, len(frames), batch_size):
            batch = to_device(frames.batch(list(range(start, min(start + batch_size, len(frames))))), device)
            if source == "truth":
                texture = truth_rbuffer(method, batch, textures, frames.frames.bounds)
            else:
                output = generator(batch["opaque"], batch["glass"]).float()
                texture = rbuffer_from_output(method, output, batch, bounds or frames.frames.bounds,
                                              textures)["rbuffer_texture"]
            out.append(texture.float().cpu())
    return torch.cat(out)


# -- validation --------------------------------------------------------------------------------

def evaluate_renderer(model: NeuralRenderer, frames: RendererFrames, rbuffers: torch.Tensor | None,
                      device: torch.device | str = "cpu", batch_size: int = 8) -> dict:
    """Mean over frames of loss, l1, ssim (display space) and t_l1, t_ssim (refractive area)."""
    values: dict[str, list[float]] = {"loss": [], "l1": [], "ssim": [], "t_l1": [], "t_ssim": []}
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for start in range(0, len(frames), batch_size):
                positions = list(range(start, min(start + batch_size, len(frames))))
                batch = to_device(frames.batch(positions), device)
                rbuffer = rbuffers[positions].to(device) if rbuffers is not None else None
                shown = model.display_image(**renderer_arguments(model.config, batch, rbuffer))
                for i in range(len(positions)):
                    loss, _ = renderer_loss(shown[i:i + 1], batch["beauty"][i:i + 1])
                    target = display(batch["beauty"][i].double().cpu())
                    image, mask = shown[i].double().cpu(), batch["glass_mask"][i].cpu()
                    values["loss"].append(float(loss))
                    values["l1"].append(float((image - target).abs().mean()))
                    values["ssim"].append(ssim(image, target))
                    for name, value in (("t_l1", masked_l1(image, target, mask)),
                                        ("t_ssim", masked_ssim(image, target, mask))):
                        if value is not None:
                            values[name].append(value)
    finally:
        model.train(was_training)
    return {name: float(np.mean(v)) for name, v in values.items() if v}


# -- the training run ----------------------------------------------------------------------

def _check_inputs(size, steps, minutes, batch_size, lr, rbuffer_source):
    if size not in SIZES:
        raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
    if rbuffer_source not in RBUFFER_SOURCES:
        raise SsnrbError(f"unknown R-buffer source {rbuffer_source!r}; choose one of {', '.join(RBUFFER_SOURCES)}")
    check_budget(steps, minutes, batch_size, lr)


def train_renderer(dataset_dir, generator=None, rbuffer_source: str = "predicted", size: str = "s",
                   steps: int | None = None, minutes: float | None = None, out_dir="renderer_run",
                   resume: bool = False, device: str = "auto", seed: int = 0, batch_size: int = 4,
                   lr: float = 1e-3, weight_decay: float = 1e-4, warmup_steps: int = 50, use_direct: bool = False,
                   val_every: int = 200, checkpoint_every: int = 500, log_every: int = 10, keep_checkpoints: int = 3,
                   progress: bool = True, cache: bool = True) -> dict:
    """Train R on DATASET's 'train' split; returns a summary dict. See the module docstring.

    generator: a B run folder or checkpoint (its method becomes R's), or None for glassnet.
    """
    _check_inputs(size, steps, minutes, batch_size, lr, rbuffer_source)
    out_dir = Path(out_dir)
    device = resolve_device(device)
    existing = list_checkpoints(out_dir)
    if existing and not resume:
        raise SsnrbError(f"{out_dir} already holds checkpoints; pass --resume to continue it or choose another --out")

    saved = None
    if existing:  # a resumed run keeps its own B, source and settings (they define the curve)
        model, saved, optimizer_state = load_checkpoint(existing[-1], kind="renderer", size=size)
        settings = saved["train"]
        generator = saved["model"]["generator"]["checkpoint"] if saved["model"]["generator"] else None
        rbuffer_source = saved["model"]["rbuffer_source"] or rbuffer_source
        use_direct = saved["model"]["use_direct"]
        seed, batch_size, lr = settings["seed"], settings["batch_size"], settings["lr"]
        weight_decay, warmup_steps = settings["weight_decay"], settings["warmup_steps"]
        if steps is None and minutes is None:
            steps, minutes = settings["steps"], settings["minutes"]

    # data
    manifest = contract.read_manifest(dataset_dir)
    if use_direct and "direct" not in contract.OPAQUE_GROUPS:
        raise SsnrbError("this dataset contract has no direct-light pass")
    train_frames = RendererFrames(dataset_dir, "train", cache=cache, manifest=manifest, with_direct=use_direct)
    val_frames = (RendererFrames(dataset_dir, "val", cache=cache, manifest=manifest, with_direct=use_direct)
                  if contract.frames_of_split(manifest, "val") else None)
    dataset_info = {"schema_version": contract.SCHEMA_VERSION, "content_hash": manifest["scene"].get("content_hash"),
                    "bounds": manifest["bounds"], "glass": [g["id"] for g in manifest["glass"]],
                    "resolution": manifest["settings"]["resolution"],
                    "texture_scale": manifest["settings"]["texture_scale"],
                    "path": str(Path(dataset_dir).resolve())}  # absolute: the preview reads it from any folder

    # the frozen B and the R-buffers, once
    b_model, b_info = (load_generator_run(generator) if generator is not None else (None, None))
    if b_info is not None and b_info["dataset_hash"] != dataset_info["content_hash"]:
        raise SsnrbError(f"{b_info['checkpoint']}: B was trained on another dataset (content hash "
                         f"{b_info['dataset_hash']!r}, this one {dataset_info['content_hash']!r})")
    method = b_info["method"] if b_info is not None else "glassnet"
    if b_model is not None:
        b_model.to(device)
    source = rbuffer_source if method != "glassnet" else None
    train_rbuffers = rbuffer_textures(method, source, train_frames, b_model, device) if source else None
    val_predicted = val_truth = None
    if val_frames is not None and method != "glassnet":
        val_predicted = rbuffer_textures(method, "predicted", val_frames, b_model, device)
        val_truth = rbuffer_textures(method, "truth", val_frames, b_model, device)

    # model and optimizer, fresh or resumed
    step = 0
    if saved is not None:
        step = saved["step"]
    else:
        if resume:
            print(f"no checkpoint in {out_dir}: starting from step 0")
        torch.manual_seed(seed)
        np.random.seed(seed)
        config = RendererConfig.for_size(method, size, use_direct=use_direct, bounds=manifest["bounds"],
                                         generator=b_info, rbuffer_source=source)
        model, optimizer_state = NeuralRenderer(config), None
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
                            "weight_decay": weight_decay, "warmup_steps": warmup_steps}}
    first_step, start = step, time.monotonic()
    deadline = None if minutes is None else start + minutes * 60.0
    total = steps
    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, disable=not progress, unit="step", dynamic_ncols=True,
               desc=f"train-renderer {method}/{size}/{source or '-'} ({parameter_count(model) / 1e6:.2f} M params, "
                    f"{device.type})")

    def checkpoint() -> Path:
        path = save_checkpoint(out_dir, model, optimizer, step, run_config, rng_state())
        prune_checkpoints(out_dir, keep_checkpoints)
        return path

    def validate() -> dict:
        values = evaluate_renderer(model, val_frames, val_predicted, device, batch_size)
        if val_truth is not None:
            values.update({f"truth_{k}": v for k, v in
                           evaluate_renderer(model, val_frames, val_truth, device, batch_size).items()})
        return values

    last_loss, last_val, last_checkpoint = None, None, None
    try:
        while (total is None or step < total) and (deadline is None or time.monotonic() < deadline):
            lr_now = learning_rate(step, lr, warmup_steps, total)
            for group in optimizer.param_groups:
                group["lr"] = lr_now
            positions = batch_positions(seed, step, len(train_frames), batch_size)
            batch = to_device(train_frames.batch(positions), device)
            rbuffer = train_rbuffers[positions].to(device) if train_rbuffers is not None else None
            with autocast_for(device):
                shown = model.display_image(**renderer_arguments(model.config, batch, rbuffer))
            loss, parts = renderer_loss(shown, batch["beauty"])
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
                last_val = validate()
                log.write({"split": "val", "step": step, **last_val})
            if step % checkpoint_every == 0 or finished:
                last_checkpoint = checkpoint()
    except KeyboardInterrupt:
        if step > first_step:
            last_checkpoint = checkpoint()
        raise
    finally:
        bar.close()
        log.close()
    if last_checkpoint is None:
        last_checkpoint = existing[-1] if step == first_step and existing else checkpoint()
    return {"step": step, "train_loss": last_loss, "val": last_val, "checkpoint": str(last_checkpoint),
            "log": str(out_dir / LOG_NAME), "parameters": parameter_count(model), "device": str(device),
            "method": method, "size": size, "rbuffer_source": source, "generator": b_info,
            "seconds": round(time.monotonic() - start, 2)}


def run_train_renderer_command(args) -> int:
    """The CLI's ``train-renderer`` verb."""
    summary = train_renderer(args.dataset, generator=args.generator, rbuffer_source=args.rbuffer_source,
                             size=args.size, steps=args.steps, minutes=args.minutes, out_dir=args.out,
                             resume=args.resume, device=args.device, seed=args.seed, batch_size=args.batch_size,
                             lr=args.lr)
    val = summary["val"] or {}
    described = ", ".join(f"{k} {v:.5f}" for k, v in val.items() if isinstance(v, float))
    loss = summary["train_loss"]
    print(f"trained renderer {summary['method']}/{summary['size']} (R-buffer: {summary['rbuffer_source'] or 'none'}; "
          f"{summary['parameters']:,} parameters) to step {summary['step']} on {summary['device']} in "
          f"{summary['seconds']:.0f} s" + (f"; last train loss {loss:.5f}" if loss is not None else "")
          + (f"; val: {described}" if described else ""))
    print(f"checkpoint: {summary['checkpoint']}\nlog: {summary['log']}")
    return 0
