"""Training B, read top to bottom: settings, data, model and optimizer, then the one loop.

    python -m ssnrb train DATASET --method ssnrb --size s --steps 2000 --out RUN

Each step's batch is a pure function of seed and step, so a resumed run sees the same
frames; ``resume`` restores weights, optimizer moments, RNG states, the step and the
settings, and cuts the log back to that step (ml/train/loop.py). Metrics go to
RUN/log.jsonl, one JSON object per line. Under ``torchrun`` the same loop trains
data-parallel, rank 0 writing (ml/train/distributed.py).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from dataclasses import dataclass
from pathlib import Path


from ...errors import SsnrbError
from ...formats import contract
from ...vocabulary import BASE_ONLY_SIZE, GLASS_LAYER_MODES, PEELS_ABOVE_OBJECTS
from ..data.crops import crop_batch
from ..data.refraction_frames import RefractionFrames, supervised_mask
from ..device import autocast_for, resolve_device, to_device
from ..eval.rbuffer_metrics import evaluate_split, frames_key
from ..models.blocks import parameter_count
from ..models.build import build_generator
from ..models.checkpoint import checkpoint_stem, list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint
from ..models.inference import generator_output
from ..models.generator import BASE_METHODS, DEFAULT_TRAINING_BASE, METHODS, POSITION_METHODS, SIZES, TEXTURE_METHODS, GeneratorConfig
from ..models.losses import NDC_WEIGHT, default_world_weight, generator_loss
from ..models.peer import auxiliary_loss
from ..refraction.prior import FramesWithPrior
from . import distributed
from ...formats.run_folder import LOG_NAME
from .loop import (Cadence, JsonLog, LoopSettings, NoLog, batch_positions, dataset_info, optimizer_for,
    rng_state, run_loop, seed_everything)


@dataclass
class GeneratorSettings(LoopSettings):
    """B's curve: the loop's settings plus its loss weights and crops (ml/models/losses.py says why)."""

    tv_weight: float = 0.01
    world_weight: float | None = None  # None: the method's default (losses.default_world_weight)
    ndc_weight: float = NDC_WEIGHT
    crop: int | None = None

    # runs from before the NDC term trained on world L1 alone, on full frames
    SAVED_BEFORE = {"world_weight": 1.0, "ndc_weight": 0.0, "crop": None}

    def check(self) -> None:
        super().check()
        if self.crop is not None and self.crop < 4:
            raise SsnrbError(f"crop must be at least 4 pixels, got {self.crop}")


AUTO_CROP = "auto"


def default_crop(resolution: int) -> int | None:
    """B's crop when none is asked for (``crop="auto"``, the CLI's default): half the frame's side
    from 64 px up, full frames below; chosen by measurement (bench/results/design_choices.md)."""
    return resolution // 2 if resolution >= 64 else None


def split_settings(values: dict) -> tuple[dict, dict]:
    """Keyword arguments of ``train`` split into GeneratorSettings and Cadence fields; unknown names refused."""
    setting_names = {f.name for f in dataclasses.fields(GeneratorSettings)}
    cadence_names = {f.name for f in dataclasses.fields(Cadence)}
    unknown = sorted(set(values) - setting_names - cadence_names)
    if unknown:
        raise TypeError(f"train() got unknown settings: {', '.join(unknown)}")
    return ({k: v for k, v in values.items() if k in setting_names},
            {k: v for k, v in values.items() if k in cadence_names})


def method_base(method: str, base: str | None) -> str:
    """The head's base: what was asked where the method takes it; unasked, the analytic prior where it applies."""
    if base is None:
        return DEFAULT_TRAINING_BASE if method in BASE_METHODS else "none"
    if method in POSITION_METHODS or base == "none" or (method in BASE_METHODS and base == "analytic"):
        return base
    takes = "opaque, analytic or none" if method in POSITION_METHODS else (
        "analytic or none" if method in BASE_METHODS else "none")
    raise SsnrbError(f"a {method} head takes no {base!r} base; use --base {takes.replace(' or ', ' / ')} or leave it out")


def _check_supervision(frames: RefractionFrames) -> None:
    pixels = sum(float(supervised_mask(frames.batch([i])).sum()) for i in range(len(frames)))
    if pixels == 0:
        raise SsnrbError(f"{frames.dataset_dir}: no training frame has a glass pixel with a valid refraction "
                         f"target; check that the glass is in view of the camera and re-export")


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


class GeneratorTask:
    """One step of B: the step's (share of the) seeded batch, optional crops, forward, loss; val-split metrics."""

    def __init__(self, network, model, method, settings: GeneratorSettings, train_frames, val_frames, launch, device):
        self.network, self.model, self.method, self.settings = network, model, method, settings
        self.train_frames, self.val_frames, self.launch, self.device = train_frames, val_frames, launch, device

    def loss(self, step: int):
        s = self.settings
        # under torchrun each rank takes its share of the global batch (its crops are drawn per share)
        positions = distributed.rank_share(self.launch, batch_positions(s.seed, step, len(self.train_frames),
                                                                        s.batch_size))
        batch = self.train_frames.batch(positions)
        if s.crop is not None:
            batch = crop_batch(batch, s.crop, s.seed, step)
        batch = to_device(batch, self.device)
        with autocast_for(self.device):
            output = generator_output(self.model, batch, network=self.network, bounds=self.train_frames.bounds)
        bounds = self.train_frames.bounds
        loss, parts = generator_loss(self.method, output, batch, bounds, s.tv_weight, world_weight=s.world_weight,
                                     ndc_weight=s.ndc_weight)
        extra, extra_parts = auxiliary_loss(self.model, batch, bounds)  # the peer's third decoder
        return loss + extra, {**parts, **extra_parts}

    def validate(self):
        if self.val_frames is None:
            return None
        return evaluate_split(self.model, self.val_frames, self.settings.batch_size, self.device,
                              loss_tv_weight=self.settings.tv_weight)


def glass_slots_for(glass_layers: str, glass_objects: int) -> bool:
    """Whether B packs its glass layers into depth peels (``--glass-layers``; auto: above PEELS_ABOVE_OBJECTS)."""
    if glass_layers not in GLASS_LAYER_MODES:
        raise SsnrbError(f"unknown --glass-layers {glass_layers!r}; choose one of {', '.join(GLASS_LAYER_MODES)}")
    return glass_layers == "peels" or (glass_layers == "auto" and glass_objects > PEELS_ABOVE_OBJECTS)


@_in_process_group
def train(dataset_dir, method: str = "ssnrb", size: str = "s", out_dir="run", resume: bool = False,
          device: str = "auto", progress: bool = True, cache: bool = True, base: str | None = None,
          architecture: str = "glassnet", glass_layers: str = "auto", stop_when=None, **settings) -> dict:
    """Train B on DATASET's 'train' split; returns a summary dict. See the module docstring.

    ``settings``: any field of GeneratorSettings (seed, steps, minutes, batch_size, lr, crop: N,
    None for full frames or "auto" for ``default_crop``, ...) or Cadence (val_every, ...). A
    resumed run keeps its saved settings; only the budget (steps or minutes) may change. ``base`` is the head's offset base
    (ml/models/generator.py; None: the method's default); ``glass_layers`` "peels" packs the glass objects into
    depth peels for B's per-layer net (ml/models/blocks.glass_slots), "objects" runs it once per object, "auto"
    packs above vocabulary.PEELS_ABOVE_OBJECTS glass objects; ``stop_when``: run_loop's stop rule for a B on the
    analytic base (ml/train/gate.stall_rule: no better than the prior, stop); ``--size auto`` is
    ml/train/sizing.train_auto.
    """
    setting_values, cadence_values = split_settings(settings)
    if setting_values.get("crop") == AUTO_CROP:
        setting_values["crop"] = default_crop(contract.read_manifest(dataset_dir)["settings"]["resolution"])
    if method not in METHODS:
        raise SsnrbError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if size == BASE_ONLY_SIZE:
        return write_base_only(dataset_dir, method=method, out_dir=out_dir, base=base, device=device, cache=cache)
    if size not in SIZES:
        raise SsnrbError(f"unknown model size {size!r}; choose one of {BASE_ONLY_SIZE}, {', '.join(SIZES)} (or "
                         f"train_auto for auto)")
    fresh = GeneratorSettings(**setting_values)
    fresh.check()
    cadence = Cadence(**cadence_values)
    launch = distributed.launch_from_environment()
    out_dir = Path(out_dir)
    device = distributed.device_for(launch, resolve_device(device))
    existing = list_checkpoints(out_dir)
    if existing and not resume:
        raise SsnrbError(f"{out_dir} already holds checkpoints; pass --resume to continue it or choose another --out")

    manifest = contract.read_manifest(dataset_dir)
    dataset = dataset_info(manifest, dataset_dir)

    # model, optimizer and settings, fresh or resumed
    step, saved, optimizer_state = 0, None, None
    if existing:
        model, saved, optimizer_state = load_checkpoint(existing[-1], method=method, size=size,
                                                        dataset_hash=dataset["content_hash"])
        if model.config.architecture != architecture:  # the peer (ml/models/peer.py) or GlassNet's layout
            raise SsnrbError(f"{existing[-1]}: a {model.config.architecture} run, not {architecture}; resume it with "
                             f"--architecture {model.config.architecture} or choose another --out")
        step = saved["step"]
        run_settings = GeneratorSettings.restored(saved["train"])
    else:
        if resume and launch.is_main:
            print(f"no checkpoint in {out_dir}: starting from step 0")
        seed_everything(fresh.seed)
        config = GeneratorConfig.for_size(method, size, num_objects=len(manifest["opaque_objects"]),
                                          bounds=manifest["bounds"], base=method_base(method, base),
                                          architecture=architecture,
                                          glass_slots=glass_slots_for(glass_layers, len(manifest["glass"])))
        model = build_generator(config)
        run_settings = dataclasses.replace(fresh, world_weight=default_world_weight(method)
                                           if fresh.world_weight is None else fresh.world_weight)
    run_settings = run_settings.with_budget(fresh.steps, fresh.minutes)

    # data (under torchrun the first process per machine writes the dataset's array cache, the others then read it);
    # a B that packs its glass reads a peel dataset's peels as they are: memory follows the overlap, not the objects
    if launch.local_rank != 0:
        distributed.barrier(launch)
    train_frames = RefractionFrames(dataset_dir, "train", cache=cache, manifest=manifest,
                                    glass_as=model.config.glass_as)
    val_frames = (RefractionFrames(dataset_dir, "val", cache=cache, manifest=manifest, glass_as=model.config.glass_as)
                  if contract.frames_of_split(manifest, "val") else None)
    if launch.local_rank == 0:
        distributed.barrier(launch)
    _check_supervision(train_frames)
    if method in TEXTURE_METHODS:
        train_frames.object_textures()  # fail now, not at the first validation, when textures are missing
    if model.config.base == "analytic":  # B's inputs include the prior: computed once per frame, on full frames
        train_frames = FramesWithPrior(train_frames)
        val_frames = FramesWithPrior(val_frames) if val_frames is not None else None
    distributed.check_batch_size(launch, run_settings.batch_size)
    optimizer = optimizer_for(model, run_settings, device, saved, optimizer_state)
    # `network` runs the steps (DDP under torchrun: it averages the gradients); `model` is the network
    # itself, which checkpoints (no "module." prefix) and validation use. Wrapping is a collective, so
    # no rank writes below before every rank has read the run folder above.
    network = distributed.wrap_model(launch, model, device)
    if launch.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    log = JsonLog(out_dir / LOG_NAME, keep_until_step=step if existing else None) if launch.is_main else NoLog()
    run_config = {"dataset": dataset, "train": run_settings.as_dict()}

    def save(at_step: int) -> Path:
        if not launch.is_main:  # rank 0 writes it; the others know its name
            return out_dir / f"{checkpoint_stem(at_step)}.json"
        path = save_checkpoint(out_dir, model, optimizer, at_step, run_config, rng_state())
        prune_checkpoints(out_dir, cadence.keep_checkpoints)
        return path

    task = GeneratorTask(network, model, method, run_settings, train_frames, val_frames, launch, device)
    if model.config.base != "analytic":
        stop_when = None
    result = run_loop(task, model, optimizer, run_settings, cadence, step, save, log,
                      description=f"train {method}/{size} ({parameter_count(model) / 1e6:.2f} M params, {device.type})",
                      last_saved=existing[-1] if existing else None, progress=progress, launch=launch, device=device,
                      stop_when=stop_when)
    return {"step": result.step, "train_loss": result.train_loss, "val": result.val,
            "checkpoint": str(result.checkpoint), "log": str(out_dir / LOG_NAME), "parameters": parameter_count(model),
            "device": str(device), "method": method, "size": size, "seconds": result.seconds,
            "stopped": result.stopped}


def write_base_only(dataset_dir, method: str = "ssnrb", out_dir="run", base: str | None = None, device: str = "auto",
                    cache: bool = True, per_frame: tuple[str, ...] = ()) -> dict:
    """``--size none``: B with no network (its base alone: the analytic prior by default), written as a run at
    step 0 with its validation numbers in the log, in seconds. A run folder that holds one already is kept.
    ``per_frame``: metrics whose val values per frame the summary's ``val`` also holds (evaluate_split)."""
    out_dir = Path(out_dir)
    manifest = contract.read_manifest(dataset_dir)
    dataset = dataset_info(manifest, dataset_dir)
    device = resolve_device(device)
    existing = list_checkpoints(out_dir)
    if existing:
        model, _, _ = load_checkpoint(existing[-1], method=method, size=BASE_ONLY_SIZE,
                                      dataset_hash=dataset["content_hash"])
    else:
        config = GeneratorConfig.for_size(method, BASE_ONLY_SIZE, bounds=manifest["bounds"],
                                          base=base or DEFAULT_TRAINING_BASE,
                                          num_objects=len(manifest.get("opaque_objects", [])))
        model = build_generator(config)
    val = None
    if contract.frames_of_split(manifest, "val"):
        frames = RefractionFrames(dataset_dir, "val", cache=cache, manifest=manifest,
                                  glass_as=model.config.glass_as)
        val = evaluate_split(model.to(device), FramesWithPrior(frames) if model.config.base == "analytic" else frames,
                             device=device, per_frame=per_frame)
    if existing:
        checkpoint = existing[-1]
    else:
        out_dir.mkdir(parents=True, exist_ok=True)
        log = JsonLog(out_dir / LOG_NAME, keep_until_step=None)
        if val is not None:
            lists = {frames_key(name) for name in per_frame}  # for the caller; not log lines
            log.write({"split": "val", "step": 0, **{k: v for k, v in val.items() if k not in lists}})
        log.close()
        checkpoint = save_checkpoint(out_dir, model, None, 0, {"dataset": dataset, "train": None}, rng_state())
    return {"step": 0, "train_loss": None, "val": val, "checkpoint": str(checkpoint), "log": str(out_dir / LOG_NAME),
            "parameters": 0, "device": str(device), "method": method, "size": BASE_ONLY_SIZE, "seconds": 0.0}
