"""Checkpoints of B and R: safetensors tensors + a JSON config; never pickle, never torch.load.

A checkpoint ``step_0000150`` in a run folder is three files:

    step_0000150.safetensors            model weights
    step_0000150.optimizer.safetensors  optimizer tensors (AdamW moments, step counts)
    step_0000150.json                   config: method, size, model arguments, dataset
                                        schema version and content hash, step, training
                                        settings, optimizer hyper-parameters, RNG states,
                                        and the SHA-256 of both tensor files

Each file is written to a temporary name and renamed; the JSON goes last and names the
hashes of its tensor files, so a checkpoint exists exactly when its JSON exists and the
hashes match.

The config's ``kind`` says which network it holds: ``generator`` (B, ml/models/generator.py) or
``renderer`` (R, ml/models/renderer.py). Checkpoints written before ``kind`` existed are B's.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import torch

from ...errors import SsnrbError
from ...formats import contract
# the file names and the JSON config are read without torch too (the Blender side): formats/run_folder.py
from ...formats.run_folder import (CHECKPOINT_SCHEMA, CHECKPOINT_VERSION, STEM_PATTERN, check_safetensors_header,
    checkpoint_kind, checkpoint_stem, list_checkpoints, read_checkpoint_config, resolve_checkpoint)
from .build import build_generator
from .generator import GeneratorConfig, RBufferGenerator

KINDS = ("generator", "renderer")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _atomic_save_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    from safetensors.torch import save_file

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, tmp)
        contract.readable_by_others(tmp)  # after save_file: it recreates the file with mode 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Read a safetensors file; anything else (pickle, zip, truncated) is a clear error."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    check_safetensors_header(path)
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise SsnrbError(f"{path}: damaged safetensors file ({error}); use an earlier checkpoint")


def _flatten_optimizer(state_dict: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, scalars = {}, {}
    for parameter_id, state in state_dict["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{parameter_id}.{key}"] = value
            else:
                scalars[f"{parameter_id}.{key}"] = value
    return tensors, {"param_groups": state_dict["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for name, value in list(tensors.items()) + list(meta.get("scalars", {}).items()):
        parameter_id, key = name.split(".", 1)
        state.setdefault(int(parameter_id), {})[key] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(run_dir: os.PathLike | str, model: RBufferGenerator, optimizer: torch.optim.Optimizer | None,
                    step: int, run_config: dict, rng_state: dict | None = None) -> Path:
    """Write checkpoint ``step`` into run_dir; returns the JSON path.

    run_config holds at least ``dataset`` = {content_hash, schema_version, ...} and any
    training settings to restore on resume.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    stem = checkpoint_stem(step)
    weights_path = run_dir / f"{stem}.safetensors"
    _atomic_save_tensors(dict(model.state_dict()), weights_path)
    files = {"weights": {"name": weights_path.name, "sha256": _sha256(weights_path)}}
    optimizer_meta = None
    if optimizer is not None:
        optimizer_tensors, optimizer_meta = _flatten_optimizer(optimizer.state_dict())
        optimizer_path = run_dir / f"{stem}.optimizer.safetensors"
        _atomic_save_tensors(optimizer_tensors, optimizer_path)
        files["optimizer"] = {"name": optimizer_path.name, "sha256": _sha256(optimizer_path)}
    config = {
        "schema": CHECKPOINT_SCHEMA, "version": CHECKPOINT_VERSION,
        "kind": getattr(model, "checkpoint_kind", "generator"),
        "method": model.config.method, "size": model.config.size, "model": model.config.as_dict(),
        "step": int(step), "files": files, "optimizer": optimizer_meta, "rng": rng_state, **run_config,
    }
    json_path = run_dir / f"{stem}.json"
    contract.atomic_write_json(json_path, config)
    return json_path


def prune_checkpoints(run_dir: os.PathLike | str, keep: int) -> None:
    for json_path in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        stem = json_path.stem
        json_path.unlink(missing_ok=True)  # the JSON first: a half-pruned checkpoint is simply absent
        for suffix in (".safetensors", ".optimizer.safetensors"):
            (json_path.parent / f"{stem}{suffix}").unlink(missing_ok=True)


def _check_expectations(config: dict, method, size, dataset_hash) -> None:
    source = config["_path"]
    if method is not None and config["method"] != method:
        raise SsnrbError(f"{source}: a {config['method']!r} checkpoint, not {method!r}; choose a run folder "
                         f"trained with --method {method}")
    if size is not None and config["size"] != size:
        raise SsnrbError(f"{source}: a size {config['size']!r} model, not {size!r}")
    trained_on = (config.get("dataset") or {}).get("content_hash")
    if dataset_hash is not None and trained_on != dataset_hash:
        raise SsnrbError(f"{source}: trained on another dataset (content hash {trained_on!r}, this one "
                         f"{dataset_hash!r}); train a new run for it")


def _verified_tensors(config: dict, role: str) -> dict[str, torch.Tensor]:
    entry = config["files"][role]
    path = Path(config["_path"]).parent / entry["name"]
    tensors = _load_tensors(path)
    if _sha256(path) != entry["sha256"]:
        raise SsnrbError(f"{path}: does not match its checkpoint config (changed after saving); "
                         f"use an earlier checkpoint")
    return tensors


def _build_model(config: dict):
    kind = checkpoint_kind(config)
    if kind == "renderer":
        from .renderer import NeuralRenderer, RendererConfig

        return NeuralRenderer(RendererConfig(**config["model"]))
    return build_generator(GeneratorConfig(**config["model"]))  # its architecture (ml/models/peer.py) or GlassNet's


def load_checkpoint(path: os.PathLike | str, method: str | None = None, size: str | None = None,
                    dataset_hash: str | None = None, map_location: str | torch.device = "cpu",
                    kind: str | None = "generator"):
    """-> (model, config, optimizer_state or None). Rejects another kind, method, size, schema or dataset.

    kind: "generator" (B, the default), "renderer" (R), or None for whichever it holds.
    """
    config = read_checkpoint_config(path)
    found = checkpoint_kind(config)
    if found not in KINDS:
        raise SsnrbError(f"{config['_path']}: unknown checkpoint kind {found!r}")
    if kind is not None and found != kind:
        hint = {"renderer": "an R run (ssnrb train-renderer)", "generator": "a B run (ssnrb train)"}
        raise SsnrbError(f"{config['_path']}: a {found} checkpoint, not a {kind}; pass {hint[kind]}")
    _check_expectations(config, method, size, dataset_hash)
    try:
        model = _build_model(config)
    except TypeError as error:
        raise SsnrbError(f"{config['_path']}: model arguments not understood ({error})")
    weights = _verified_tensors(config, "weights")
    try:
        model.load_state_dict(weights)
    except RuntimeError as error:
        raise SsnrbError(f"{config['_path']}: weights do not fit the model it describes ({str(error)[:300]})")
    model.to(map_location)
    optimizer_state = None
    if "optimizer" in config["files"] and config.get("optimizer") is not None:
        optimizer_state = _unflatten_optimizer(_verified_tensors(config, "optimizer"), config["optimizer"])
    return model, config, optimizer_state


def load_generator(path: os.PathLike | str, map_location: str | torch.device = "cpu") -> RBufferGenerator:
    """Just the trained model (for inference), in eval mode."""
    model, _, _ = load_checkpoint(path, map_location=map_location)
    return model.eval()


def load_renderer(path: os.PathLike | str, map_location: str | torch.device = "cpu"):
    """A trained neural renderer R (ml/models/renderer.py), in eval mode."""
    model, _, _ = load_checkpoint(path, map_location=map_location, kind="renderer")
    return model.eval()
