"""Where tensors run: the device a user names (auto = CUDA, then MPS, then CPU), moving batches there, autocast."""

from __future__ import annotations

import torch
from ..errors import SsnrbError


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


def autocast_for(device: torch.device):
    # bfloat16 needs no loss scaling; GPUs without it train in float32.
    enabled = device.type == "cuda" and torch.cuda.is_bf16_supported()
    return torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=enabled) if enabled \
        else torch.autocast(device_type="cpu", enabled=False)


def for_inference(model: torch.nn.Module) -> torch.nn.Module:
    """The model in eval mode with channels_last weights: the fastest torch path that keeps fp32's results here
    (the convolutions follow the weights' layout; bench/results/speed.md: up to 27 % faster, max difference
    from contiguous weights ~1e-6; bf16 autocast is 10-100x slower on a CPU without AMX or AVX-512 BF16)."""
    return model.eval().to(memory_format=torch.channels_last)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


