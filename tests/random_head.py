"""A trained run's head replaced by a seeded random one and saved as its latest checkpoint.

A B trained a few steps still outputs about its base (it starts there exactly), which a graph that lost
the head would match too; parity tests compare a head whose output is far from the base.
"""

import torch

from ssnrb.ml.models.checkpoint import list_checkpoints, load_checkpoint, save_checkpoint


def save_random_head(run, seed: int = 0, scale: float = 0.1) -> None:
    model, config, _ = load_checkpoint(list_checkpoints(run)[-1])  # the trained B, whatever a gate ships
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.head.parameters():
            parameter.copy_(scale * torch.randn(parameter.shape, generator=generator))
    save_checkpoint(run, model, None, config["step"] + 1, {"dataset": config["dataset"], "train": config["train"]})
