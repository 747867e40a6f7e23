"""Data-parallel training under ``torchrun`` (DistributedDataParallel), for ml/train/train_generator.py.

    torchrun --nproc-per-node 4 -m ssnrb train DATASET --size s --batch-size 16 --out RUN

torchrun starts one process per GPU and tells each who it is through the environment
(``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``); a plain
``python -m ssnrb train`` sees none of it and trains in one process as before.

The split of the work: every rank builds the same global batch (a pure function of seed and
step) and takes its share; DDP averages the gradients, so every rank applies the same
update and holds the same weights; rank 0 alone writes the run folder (log, checkpoints)
and validates. The backend is NCCL on CUDA (device ``cuda:LOCAL_RANK``) and gloo on the CPU.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from ...errors import SsnrbError


@dataclass(frozen=True)
class Launch:
    """Who this process is in the job; world_size 1 is an ordinary single-process run."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes the run folder and prints."""
        return self.rank == 0


SINGLE_PROCESS = Launch()


def _environment_int(name: str) -> int:
    try:
        return int(os.environ[name])
    except KeyError:
        raise SsnrbError(f"WORLD_SIZE is set but {name} is not: start distributed training with torchrun "
                         f"(torchrun --nproc-per-node N -m ssnrb train ...), which sets both")
    except ValueError:
        raise SsnrbError(f"environment variable {name}={os.environ[name]!r} is not an integer; "
                         f"start distributed training with torchrun")


def launch_from_environment() -> Launch:
    """The torchrun launch this process belongs to, or SINGLE_PROCESS without one."""
    if "WORLD_SIZE" not in os.environ:
        return SINGLE_PROCESS
    world_size = _environment_int("WORLD_SIZE")
    if world_size <= 1:
        return SINGLE_PROCESS
    rank, local_rank = _environment_int("RANK"), _environment_int("LOCAL_RANK")
    if not 0 <= rank < world_size:
        raise SsnrbError(f"RANK={rank} is outside 0..{world_size - 1} (WORLD_SIZE={world_size}); "
                         f"start distributed training with torchrun")
    return Launch(rank=rank, local_rank=local_rank, world_size=world_size)


def device_for(launch: Launch, device: torch.device) -> torch.device:
    """Each rank's own device: cuda:LOCAL_RANK on GPUs, the CPU otherwise."""
    if not launch.distributed:
        return device
    if device.type == "cuda":
        if launch.local_rank >= torch.cuda.device_count():
            raise SsnrbError(f"rank {launch.rank} wants cuda:{launch.local_rank} but this machine has "
                             f"{torch.cuda.device_count()} CUDA device(s); lower --nproc-per-node")
        return torch.device("cuda", launch.local_rank)
    if device.type != "cpu":
        raise SsnrbError(f"distributed training runs on CUDA (NCCL) or the CPU (gloo), not on {device.type}; "
                         f"pass --device cuda or --device cpu")
    return device


def check_batch_size(launch: Launch, batch_size: int) -> None:
    if batch_size % launch.world_size:
        raise SsnrbError(f"--batch-size {batch_size} is the global batch and must split evenly over "
                         f"{launch.world_size} processes; choose a multiple of {launch.world_size}")


@contextmanager
def process_group(launch: Launch, device: torch.device):
    """Join the job's process group for the duration of a run; leave it also on errors and Ctrl-C.

    A group that the caller already set up (train() called from its own torchrun script) is
    used as it is and left for the caller to close.
    """
    import torch.distributed as dist

    if not launch.distributed or dist.is_initialized():
        yield
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend=backend, rank=launch.rank, world_size=launch.world_size,
                            device_id=device if device.type == "cuda" else None)
    try:
        yield
    finally:
        dist.destroy_process_group()


def barrier(launch: Launch) -> None:
    if launch.distributed:
        import torch.distributed as dist

        dist.barrier()


def rank_share(launch: Launch, positions: list[int]) -> list[int]:
    """This rank's frames of the global batch (every world_size-th, starting at its rank)."""
    return positions[launch.rank::launch.world_size]


def wrap_model(launch: Launch, model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """DDP around the model (it broadcasts rank 0's weights to all ranks); the model itself alone."""
    if not launch.distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The network inside DDP: its state_dict has no ``module.`` prefix, as in a single-process run."""
    return getattr(model, "module", model)


def mean_over_ranks(launch: Launch, values: torch.Tensor) -> torch.Tensor:
    """The mean of a (small) tensor over all ranks; the tensor itself in one process."""
    if not launch.distributed:
        return values
    import torch.distributed as dist

    values = values.detach().clone()
    dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values / launch.world_size


def sum_over_ranks(launch: Launch, values: torch.Tensor) -> torch.Tensor:
    """The sum of a (small) tensor over all ranks, without gradient; the tensor itself in one process."""
    if not launch.distributed:
        return values
    import torch.distributed as dist

    values = values.detach().clone()
    dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def summed_loss(launch: Launch, loss: float, parts: dict[str, float],
                device: torch.device) -> tuple[float, dict[str, float]]:
    """The global loss and its parts: the sum of the ranks' shares (one small all-reduce), for the log.

    Each rank's loss terms are its share of the global masked means (the loop counts
    masked pixels over every rank, ml/models/losses.counts_summed_by), so their sum is the
    loss one process computes on the whole global batch.
    """
    values = sum_over_ranks(launch, torch.tensor([loss, *parts.values()], dtype=torch.float64, device=device))
    values = values.tolist()
    return values[0], dict(zip(parts, values[1:]))


def agree(launch: Launch, decision: bool, device: torch.device) -> bool:
    """Rank 0's decision on every rank (a time budget runs out at slightly different moments per rank)."""
    if not launch.distributed:
        return decision
    import torch.distributed as dist

    flag = torch.tensor([1.0 if decision else 0.0], device=device)
    dist.broadcast(flag, src=0)
    return bool(flag.item())
