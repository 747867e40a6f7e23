"""Validation of R: display-space loss, L1, SSIM and their refractive-area versions, averaged over frames."""

from __future__ import annotations

import numpy as np
import torch

from ..data.renderer_frames import RendererFrames
from ..image.display import display
from .image_metrics import masked_l1, masked_ssim, ssim
from ..models.renderer import NeuralRenderer, renderer_arguments, renderer_loss
from ..device import to_device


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


