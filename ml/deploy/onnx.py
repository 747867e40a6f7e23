"""A trained B or R as an ONNX file: what Blender (no torch) and game engines run.

    python -m ssnrb onnx RUN [--out FILE.onnx]     (default RUN/generator.onnx or RUN/renderer.onnx)

The graph is the network alone, float32, batch, height, width and glass-layer count
dynamic (the layer sum is a reshape + ReduceSum, so any count L >= 1 runs):

- B (every method, either architecture): inputs ``opaque`` (N, 14, H, W) and ``glass``
  (N, L, 17, H, W) as formats/frames.generator_inputs builds them; output ``output``
  (N, C, H, W), the raw head (ml/models/generator.py: ssnrb's world position normalised by the
  scene box, screen's NDC, uv's UV + object logits, hybrid's all three).
- R: inputs ``opaque``, ``glass``, ``glass_mask`` (N, 1, H, W), then ``rbuffer``
  (N, 3, H, W) unless glassnet, ``direct`` (N, 3, H, W) if trained with it and ``albedo``
  (N, 3, H, W; ml/image/pixel_filter.py) for the factored head; output
  ``radiance`` (N, 3, H, W), linear HDR.

W2S projection and the texture lookup stay outside the graph: they need the frame's
camera and the engine's own screen texture (ssnrb_addon/numpy_rbuffer.py does them in
numpy). The metadata_props (keys in formats/run_folder.ONNX_KEYS) carry the checkpoint
config (bounds, dataset), the dataset content hash, the step and the weights' SHA-256,
and the channel layout of every input and output, so a reader can check what it got.

The exporter is torch's TorchScript-based one (``dynamo=False``): it needs only the
``onnx`` package, where the torch.export-based one also needs onnxscript.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from pathlib import Path

import torch
import torch.nn as nn


from ...errors import SsnrbError
from ...formats import run_folder
from ...formats import contract
from ...formats.frames import GLASS_CHANNELS, GLASS_INPUT_LAYOUT, OPAQUE_CHANNELS, OPAQUE_INPUT_LAYOUT
from ..refraction.prior import PRIOR_CHANNELS, PRIOR_LAYOUT

OPSET = 17
# the traced example: a size no UNet level divides and two glass layers, so neither is frozen into the graph
TRACE_HEIGHT, TRACE_WIDTH, TRACE_LAYERS = 21, 19, 2


def output_layout(method: str, num_objects: int) -> list[list]:
    """(name, channels) of B's raw head output, in order (ml/models/generator.py's heads)."""
    logits = ["object_logits", num_objects + 1]  # class 0 = background, k = opaque object k
    if method == "ssnrb":
        return [["world_position_normalised", 3]]
    if method == "screen":
        return [["ndc", 2]]
    if method == "uv":
        return [["uv", 2], logits]
    if method == "hybrid":
        return [["world_position_normalised", 3], ["uv", 2], logits]
    raise SsnrbError(f"unknown method {method!r}")


class RendererGraph(nn.Module):
    """R with positional inputs only (ONNX has no optional arguments): those its config uses."""

    def __init__(self, renderer: nn.Module):
        super().__init__()
        self.renderer = renderer
        config = renderer.config
        self.input_names = ["opaque", "glass", "glass_mask"] + (["rbuffer"] if config.rbuffer_channels else []) \
            + (["direct"] if config.use_direct else []) + (["albedo"] if config.head == "factored" else [])

    def forward(self, *inputs):
        return self.renderer(**dict(zip(self.input_names, inputs)))


def _layouts(kind: str, model_config) -> tuple[dict, dict]:
    """The metadata's description of the inputs and outputs: shape names and channel layout."""
    inputs = {"opaque": {"shape": ["batch", OPAQUE_CHANNELS, "height", "width"], "channels": OPAQUE_INPUT_LAYOUT},
              "glass": {"shape": ["batch", "layers", GLASS_CHANNELS, "height", "width"],
                        "channels": GLASS_INPUT_LAYOUT}}
    if kind == "generator":
        channels = output_layout(model_config.method, model_config.num_objects)
        outputs = {"output": {"shape": ["batch", sum(c for _, c in channels), "height", "width"],
                              "channels": channels}}
        if model_config.prior_channels:  # the analytic base: the engine feeds the prior (ml/refraction/prior.py)
            inputs["prior"] = {"shape": ["batch", PRIOR_CHANNELS, "height", "width"],
                               "channels": [list(entry) for entry in PRIOR_LAYOUT]}
        return inputs, outputs
    inputs["glass_mask"] = {"shape": ["batch", 1, "height", "width"], "channels": [["glass_mask", 1]]}
    if model_config.rbuffer_channels:
        inputs["rbuffer"] = {"shape": ["batch", 3, "height", "width"], "channels": [["rbuffer_texture_rgb", 3]]}
    if model_config.use_direct:
        inputs["direct"] = {"shape": ["batch", 3, "height", "width"], "channels": [["direct_light_rgb", 3]]}
    if getattr(model_config, "head", "direct") == "factored":
        inputs["albedo"] = {"shape": ["batch", 3, "height", "width"], "channels": [["filtered_albedo_rgb", 3]]}
    outputs = {"radiance": {"shape": ["batch", 3, "height", "width"], "channels": [["radiance_linear_rgb", 3]]}}
    return inputs, outputs


def _example(name: str, generator: torch.Generator) -> torch.Tensor:
    shapes = {"opaque": (1, OPAQUE_CHANNELS, TRACE_HEIGHT, TRACE_WIDTH),
              "glass": (1, TRACE_LAYERS, GLASS_CHANNELS, TRACE_HEIGHT, TRACE_WIDTH),
              "glass_mask": (1, 1, TRACE_HEIGHT, TRACE_WIDTH), "rbuffer": (1, 3, TRACE_HEIGHT, TRACE_WIDTH),
              "direct": (1, 3, TRACE_HEIGHT, TRACE_WIDTH), "albedo": (1, 3, TRACE_HEIGHT, TRACE_WIDTH),
              "prior": (1, PRIOR_CHANNELS, TRACE_HEIGHT, TRACE_WIDTH)}
    return torch.rand(shapes[name], generator=generator)


def _dynamic_axes(names) -> dict:
    image = {0: "batch", 2: "height", 3: "width"}
    return {name: ({0: "batch", 1: "layers", 3: "height", 4: "width"} if name == "glass" else image)
            for name in names}


def export_onnx(run: os.PathLike | str, out: os.PathLike | str | None = None) -> Path:
    """Export the checkpoint ``run`` stands for (B or R: a run folder's shipped one, run_folder.shipped_checkpoint)
    to ``out``; returns the path written.

    The file appears by an atomic rename once checked (onnx.checker), so a reader never
    sees half a network.
    """
    import onnx

    from ..models.checkpoint import load_checkpoint

    model, config, _ = load_checkpoint(run, kind=None)
    model = model.eval()
    kind = run_folder.checkpoint_kind(config)
    # default: beside the checkpoint, or in the run folder given (whose shipped candidate may live in candidates/)
    folder = Path(run) if Path(run).is_dir() else Path(config["_path"]).parent
    out = Path(out) if out is not None else run_folder.onnx_path(folder, kind)
    if out.suffix != ".onnx":
        raise SsnrbError(f"{out}: the ONNX file's name must end in .onnx")
    if kind == "generator":
        graph, output_names = model, ["output"]
        input_names = ["opaque", "glass"] + (["prior"] if model.config.prior_channels else [])
    else:
        graph = RendererGraph(model)
        input_names, output_names = graph.input_names, ["radiance"]
    example = torch.Generator().manual_seed(0)
    arguments = tuple(_example(name, example) for name in input_names)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            # shape checks in Python (check_glass_layers) trace as constants: harmless, and noisy
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            # encode_positions' channel mask: 1-D, the one case that warning says is exported correctly
            warnings.filterwarnings("ignore", message=".*aten::index operator with indices of type Byte.*")
            with torch.no_grad():
                torch.onnx.export(graph, arguments, tmp, dynamo=False, opset_version=OPSET, input_names=input_names,
                                  output_names=output_names, dynamic_axes=_dynamic_axes(input_names + output_names))
        proto = onnx.load(tmp)
        inputs, outputs = _layouts(kind, model.config)
        saved = {k: v for k, v in config.items() if k not in ("rng", "optimizer", "_path")}
        metadata = {
            "ssnrb.schema": run_folder.ONNX_SCHEMA, "ssnrb.version": str(run_folder.ONNX_VERSION),
            "ssnrb.kind": kind, "ssnrb.method": config["method"],
            "ssnrb.architecture": getattr(model.config, "architecture", "glassnet"),
            "ssnrb.step": str(config["step"]),
            "ssnrb.dataset_hash": str((config.get("dataset") or {}).get("content_hash")),
            "ssnrb.weights_sha256": config["files"]["weights"]["sha256"],
            "ssnrb.config": json.dumps(saved, sort_keys=True),
            "ssnrb.inputs": json.dumps(inputs), "ssnrb.outputs": json.dumps(outputs),
        }
        assert tuple(metadata) == run_folder.ONNX_KEYS
        for key, value in metadata.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        proto.producer_name, proto.doc_string = "ssnrb", f"SSNRB {kind} ({config['method']}), step {config['step']}"
        onnx.checker.check_model(proto)
        onnx.save(proto, tmp)
        contract.readable_by_others(tmp)
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return out


