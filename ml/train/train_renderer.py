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

The loss is L1 + DSSIM of display images (ml/models/renderer.renderer_loss; display space
is sRGB(x / (1 + x)), ml/image/display.py). It trains in the one loop of ml/train/loop.py (seeded batch order, learning-rate
schedule, RNG state, JSONL log, settings restored on resume): atomic safetensors
checkpoints with a JSON config that names the method, size, R-buffer source and the B
checkpoint (path, step, weights hash); ``resume`` continues the same curve.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path


from ...errors import SsnrbError
from ...formats import contract
from ...vocabulary import RBUFFER_SOURCES
from ..data.renderer_frames import RendererFrames
from ..device import autocast_for, resolve_device, to_device
from ..eval.renderer_metrics import evaluate_renderer
from ..models.blocks import parameter_count
from ..models.checkpoint import list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint
from ..models.generator import SIZES
from ..models.inference import load_generator_run, rbuffer_textures
from ..models.renderer import NeuralRenderer, RendererConfig, renderer_arguments, renderer_loss
from ...formats.run_folder import LOG_NAME
from .loop import (Cadence, JsonLog, LoopSettings, batch_positions, dataset_info, optimizer_for, rng_state,
    run_loop, seed_everything)


@dataclass
class RendererSettings(LoopSettings):
    """R's curve: the loop's settings (R's loss has no weights to set)."""


class RendererTask:
    """One step of R: the seeded batch, its R-buffer textures (computed once), display-space L1 + DSSIM."""

    def __init__(self, model, settings, train_frames, train_rbuffers, validate, device):
        self.model, self.settings, self.train_frames = model, settings, train_frames
        self.train_rbuffers, self._validate, self.device = train_rbuffers, validate, device

    def loss(self, step: int):
        positions = batch_positions(self.settings.seed, step, len(self.train_frames), self.settings.batch_size)
        batch = to_device(self.train_frames.batch(positions), self.device)
        rbuffer = self.train_rbuffers[positions].to(self.device) if self.train_rbuffers is not None else None
        with autocast_for(self.device):
            shown = self.model.display_image(**renderer_arguments(self.model.config, batch, rbuffer))
        return renderer_loss(shown, batch["beauty"])

    def validate(self):
        return self._validate()


def train_renderer(dataset_dir, generator=None, rbuffer_source: str = "predicted", size: str = "s",
                   out_dir="renderer_run", resume: bool = False, device: str = "auto", use_direct: bool = True,
                   progress: bool = True, cache: bool = True, head: str | None = None, **settings) -> dict:
    """Train R on DATASET's 'train' split; returns a summary dict. See the module docstring.

    generator: a B run folder or checkpoint (its method becomes R's), or None for glassnet.
    head: R's output form (ml/models/renderer.py; None: the default); a resumed run keeps its own.
    use_direct: feed R the exported direct-light pass, by default (chosen by measurement, EEVEE's pass
    in its place included: bench/results/renderer_head.md); a resumed run keeps its own.
    ``settings``: fields of RendererSettings (seed, steps, minutes, batch_size, lr, ...) or
    Cadence (val_every, ...); a resumed run keeps its saved settings but for the budget.
    """
    names = {f.name for f in dataclasses.fields(RendererSettings)}
    cadence_names = {f.name for f in dataclasses.fields(Cadence)}
    unknown = sorted(set(settings) - names - cadence_names)
    if unknown:
        raise TypeError(f"train_renderer() got unknown settings: {', '.join(unknown)}")
    if size not in SIZES:
        raise SsnrbError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
    if rbuffer_source not in RBUFFER_SOURCES:
        raise SsnrbError(f"unknown R-buffer source {rbuffer_source!r}; choose one of {', '.join(RBUFFER_SOURCES)}")
    fresh = RendererSettings(**{k: v for k, v in settings.items() if k in names})
    fresh.check()
    cadence = Cadence(**{k: v for k, v in settings.items() if k in cadence_names})
    out_dir = Path(out_dir)
    device = resolve_device(device)
    existing = list_checkpoints(out_dir)
    if existing and not resume:
        raise SsnrbError(f"{out_dir} already holds checkpoints; pass --resume to continue it or choose another --out")

    saved, optimizer_state = None, None
    if existing:  # a resumed run keeps its own B, source and settings (they define the curve)
        model, saved, optimizer_state = load_checkpoint(existing[-1], kind="renderer", size=size)
        generator = saved["model"]["generator"]["checkpoint"] if saved["model"]["generator"] else None
        rbuffer_source = saved["model"]["rbuffer_source"] or rbuffer_source
        use_direct = saved["model"]["use_direct"]
        run_settings = RendererSettings.restored(saved["train"])
    else:
        run_settings = fresh
    run_settings = run_settings.with_budget(fresh.steps, fresh.minutes)

    # data
    manifest = contract.read_manifest(dataset_dir)
    if use_direct and "direct" not in contract.OPAQUE_GROUPS:
        raise SsnrbError("this dataset contract has no direct-light pass")
    train_frames = RendererFrames(dataset_dir, "train", cache=cache, manifest=manifest, with_direct=use_direct)
    val_frames = (RendererFrames(dataset_dir, "val", cache=cache, manifest=manifest, with_direct=use_direct)
                  if contract.frames_of_split(manifest, "val") else None)
    dataset = dataset_info(manifest, dataset_dir)

    # the frozen B and the R-buffers, once
    b_model, b_info = (load_generator_run(generator) if generator is not None else (None, None))
    if b_info is not None and b_info["dataset_hash"] != dataset["content_hash"]:
        raise SsnrbError(f"{b_info['checkpoint']}: B was trained on another dataset (content hash "
                         f"{b_info['dataset_hash']!r}, this one {dataset['content_hash']!r})")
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
        seed_everything(run_settings.seed)
        config = RendererConfig.for_size(method, size, use_direct=use_direct, bounds=manifest["bounds"],
                                         generator=b_info, rbuffer_source=source,
                                         **({"head": head} if head is not None else {}))
        model = NeuralRenderer(config)
    optimizer = optimizer_for(model, run_settings, device, saved, optimizer_state)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = JsonLog(out_dir / LOG_NAME, keep_until_step=step if existing else None)
    run_config = {"dataset": dataset, "train": run_settings.as_dict()}

    def save(at_step: int) -> Path:
        path = save_checkpoint(out_dir, model, optimizer, at_step, run_config, rng_state())
        prune_checkpoints(out_dir, cadence.keep_checkpoints)
        return path

    def validate() -> dict | None:
        if val_frames is None:
            return None
        values = evaluate_renderer(model, val_frames, val_predicted, device, run_settings.batch_size)
        if val_truth is not None:
            values.update({f"truth_{k}": v for k, v in
                           evaluate_renderer(model, val_frames, val_truth, device, run_settings.batch_size).items()})
        return values

    task = RendererTask(model, run_settings, train_frames, train_rbuffers, validate, device)
    result = run_loop(task, model, optimizer, run_settings, cadence, step, save, log,
                      description=f"train-renderer {method}/{size}/{source or '-'} "
                                  f"({parameter_count(model) / 1e6:.2f} M params, {device.type})",
                      last_saved=existing[-1] if existing else None, progress=progress, device=device)
    return {"step": result.step, "train_loss": result.train_loss, "val": result.val,
            "checkpoint": str(result.checkpoint), "log": str(out_dir / LOG_NAME), "parameters": parameter_count(model),
            "device": str(device), "method": method, "size": size, "rbuffer_source": source, "generator": b_info,
            "seconds": result.seconds}
