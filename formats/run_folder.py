"""A run folder's files by name, without torch: checkpoints, the training log, the ONNX networks.

    RUN/step_0000150.json               checkpoint config (ml/models/checkpoint.py writes it last)
    RUN/step_0000150.safetensors        weights (+ .optimizer.safetensors)
    RUN/log.jsonl                       one JSON object per logged step (ml/train/train_generator.py)
    RUN/generator.onnx, renderer.onnx   the trained B / R for ONNX Runtime (ml/deploy/onnx.py)
    RUN/shipped.json                    the gate's choice among the trained B and B without a network
    RUN/candidates/NAME/step_*.json     (ml/train/gate.py): what a run folder stands for when it is read

The Blender side (Bake progress, preview) reads these with a Python that has no torch,
the trainer writes them; both take the names from here.
"""

from __future__ import annotations

import json
import os
import re
import struct
from pathlib import Path

from ..errors import SsnrbError
from . import contract

CHECKPOINT_SCHEMA = "ssnrb.checkpoint"
CHECKPOINT_VERSION = 1
STEM_PATTERN = re.compile(r"^step_(\d{7,})$")
LOG_NAME = "log.jsonl"
SHIPPED_NAME = "shipped.json"
ERROR_IMAGE_NAME = "bake_error.png"  # the shipped candidate's albedo error on one val frame
CANDIDATES_DIR = "candidates"
TRAINED_CANDIDATE = "trained"  # the run's own checkpoints (the latest)
ONNX_FILE_NAMES = {"generator": "generator.onnx", "renderer": "renderer.onnx"}
# keys of the ONNX file's metadata_props (ml/deploy/onnx.py writes them, ssnrb_addon/onnx_inference.py checks them)
ONNX_SCHEMA = "ssnrb.onnx"
ONNX_VERSION = 1
ONNX_KEYS = ("ssnrb.schema", "ssnrb.version", "ssnrb.kind", "ssnrb.method", "ssnrb.architecture", "ssnrb.step",
             "ssnrb.dataset_hash", "ssnrb.weights_sha256", "ssnrb.config", "ssnrb.inputs", "ssnrb.outputs")


def checkpoint_stem(step: int) -> str:
    return f"step_{step:07d}"


def checkpoint_kind(config: dict) -> str:
    """'generator' (B) or 'renderer' (R) for a checkpoint config (older configs are B's)."""
    return config.get("kind", "generator")


def onnx_path(run_dir: os.PathLike | str, kind: str = "generator") -> Path:
    """Where a run folder keeps its network of ``kind`` as ONNX."""
    return Path(run_dir) / ONNX_FILE_NAMES[kind]


def list_checkpoints(run_dir: os.PathLike | str) -> list[Path]:
    """JSON paths of the run's checkpoints, oldest step first."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in run_dir.glob("step_*.json") if (m := STEM_PATTERN.match(p.stem))]
    return [p for _, p in sorted(found)]


def shipped_record(run_dir: os.PathLike | str) -> dict | None:
    """RUN/shipped.json (the gate's choice and each candidate's val numbers), or None where the run has none."""
    path = Path(run_dir) / SHIPPED_NAME
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
        record["shipped"]
    except (ValueError, KeyError, TypeError):
        raise SsnrbError(f"{path}: damaged (not the gate's JSON); delete it and run train again, or score the run's "
                         f"checkpoints by their own paths")
    return record


def shipped_checkpoint(run_dir: os.PathLike | str) -> Path | None:
    """The checkpoint JSON a run folder stands for: the candidate RUN/shipped.json names, else the latest one."""
    run_dir = Path(run_dir)
    record = shipped_record(run_dir)
    if record is not None and record["shipped"] != TRAINED_CANDIDATE:
        found = list_checkpoints(run_dir / CANDIDATES_DIR / record["shipped"])
        if not found:
            raise SsnrbError(f"{run_dir / SHIPPED_NAME} ships {record['shipped']!r}, whose checkpoint is missing "
                             f"under {CANDIDATES_DIR}/; run train again to gate the run anew")
        return found[-1]
    checkpoints = list_checkpoints(run_dir)
    return checkpoints[-1] if checkpoints else None


def check_safetensors_header(path: Path) -> None:
    """Raise SsnrbError unless ``path`` starts like a safetensors file (8-byte length, JSON header)."""
    if not path.is_file():
        raise SsnrbError(f"{path}: checkpoint file not found")
    with open(path, "rb") as handle:
        head = handle.read(8)
        size = path.stat().st_size
        header_length = struct.unpack("<Q", head)[0] if len(head) == 8 else -1
        header = handle.read(header_length) if 0 < header_length <= size - 8 else b""
    try:
        json.loads(header.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise SsnrbError(f"{path}: not a safetensors file (a pickle or torch.save file?); SSNRB loads only "
                         f"safetensors checkpoints, never pickle")


def resolve_checkpoint(path: os.PathLike | str) -> Path:
    """A run folder (the checkpoint it ships: shipped_checkpoint), a checkpoint JSON, or its weights file -> the
    JSON path."""
    path = Path(path)
    if path.is_dir():
        shipped = shipped_checkpoint(path)
        if shipped is None:
            raise SsnrbError(f"{path}: no checkpoint (step_*.json) in this run folder; train first")
        return shipped
    if path.suffix == ".json":
        return path
    if path.name.endswith(".safetensors"):
        return path.with_name(path.name[: -len(".safetensors")].removesuffix(".optimizer") + ".json")
    check_safetensors_header(path)  # reports a pickle or foreign file clearly
    raise SsnrbError(f"{path}: expected a run folder or a checkpoint .json")


def read_checkpoint_config(path: os.PathLike | str) -> dict:
    """The checkpoint's JSON config, checked for schema and versions; ``_path`` is where it was read."""
    json_path = resolve_checkpoint(path)
    if not json_path.is_file():
        raise SsnrbError(f"{json_path}: checkpoint config not found")
    try:
        config = json.loads(json_path.read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as error:  # JSONDecodeError, bad UTF-8, absurd nesting or digits
        raise SsnrbError(f"{json_path}: not valid JSON ({error}); delete the checkpoint or train again")
    if not isinstance(config, dict) or config.get("schema") != CHECKPOINT_SCHEMA:
        raise SsnrbError(f"{json_path}: not an SSNRB checkpoint config")
    if config.get("version") != CHECKPOINT_VERSION:
        raise SsnrbError(f"{json_path}: checkpoint format version {config.get('version')!r}, this SSNRB reads "
                         f"version {CHECKPOINT_VERSION}; retrain with this version")
    dataset_version = (config.get("dataset") or {}).get("schema_version")
    if dataset_version != contract.SCHEMA_VERSION:
        raise SsnrbError(f"{json_path}: trained on dataset schema version {dataset_version!r}, this SSNRB "
                         f"reads version {contract.SCHEMA_VERSION}; re-export the dataset and retrain")
    config["_path"] = str(json_path)
    return config


def read_log(run_dir: os.PathLike | str) -> list[dict]:
    """Every entry of RUN/log.jsonl, in order."""
    path = Path(run_dir) / LOG_NAME
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def last_train_record(run_dir: os.PathLike | str, tail_bytes: int = 8192) -> dict | None:
    """The latest 'train' entry of the log, reading only its end (the Bake polls it twice a second)."""
    try:
        with open(Path(run_dir) / LOG_NAME, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            handle.seek(max(0, handle.tell() - tail_bytes))
            lines = handle.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("split") == "train":
            return record
    return None
