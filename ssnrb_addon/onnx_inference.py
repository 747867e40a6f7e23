"""Run a run folder's ONNX network with onnxruntime and numpy: the Blender side's inference, no torch.

``open_network`` refuses, with an SsnrbError naming the file, anything that is not an
ONNX file written by ``ssnrb onnx`` for the expected kind and methods (random bytes,
a foreign ONNX without SSNRB metadata, an R where a B is expected, another method), and
``open_run_generator`` also refuses a generator.onnx older than the run's latest
checkpoint — all before the caller renders anything. ``predict_rbuffer`` builds nothing
itself: its inputs are formats/frames.generator_inputs' arrays, the same the trainer feeds B; a
B on the analytic base also gets the analytic prior (image_space/analytic_prior.py, the code training used).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SsnrbError
from ..formats import run_folder
from ..formats.frames import OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
from ..formats.refraction_prior import PRIOR_POSITION
from ..image_space import analytic_prior, upsample
from ..image_space.glass_slots import glass_slots, per_object
from . import numpy_rbuffer

ONNXRUNTIME_INSTALL_HINT = "install it into Blender's Python: {python} -m pip install onnxruntime==1.31.1"
GENERATOR_METHODS = ("ssnrb", "screen", "uv", "hybrid")
OPAQUE_POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")


@dataclass
class OnnxNetwork:
    """An opened, checked SSNRB network: its onnxruntime session and what its metadata says."""

    path: Path
    session: object
    kind: str
    method: str
    step: int
    weights_sha256: str
    config: dict       # the checkpoint config it was exported from (model, dataset, train)
    inputs: dict       # input name -> {"shape", "channels"}
    outputs: dict

    @property
    def bounds(self) -> SceneBounds | None:
        """The scene box its position inputs (and ssnrb/hybrid outputs) are normalised by."""
        box = (self.config.get("model") or {}).get("bounds") or (self.config.get("dataset") or {}).get("bounds")
        return SceneBounds(tuple(box["min"]), tuple(box["max"])) if box else None

    def run(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Feed the named float32 arrays (batch axis included); -> its outputs by name."""
        feed = {name: np.ascontiguousarray(arrays[name], dtype=np.float32) for name in self.inputs}
        names = list(self.outputs)
        return dict(zip(names, self.session.run(names, feed)))


_OPEN_SESSIONS: dict = {}  # (path, mtime, size, threads) -> session: a second preview reuses the loaded network
_OPEN_SESSIONS_KEPT = 4


def _session(path: Path, threads: int):
    """An onnxruntime session of ``path``, reused while the file is unchanged (same mtime and size)."""
    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size, threads)
    if key not in _OPEN_SESSIONS:
        while len(_OPEN_SESSIONS) >= _OPEN_SESSIONS_KEPT:
            _OPEN_SESSIONS.pop(next(iter(_OPEN_SESSIONS)))
        _OPEN_SESSIONS[key] = _new_session(path, threads)
    return _OPEN_SESSIONS[key]


def _new_session(path: Path, threads: int):
    try:
        import onnxruntime
    except ModuleNotFoundError:
        import sys

        raise SsnrbError(f"{path}: running the network needs onnxruntime, which this Python lacks; "
                         + ONNXRUNTIME_INSTALL_HINT.format(python=sys.executable))
    options = onnxruntime.SessionOptions()
    if threads:
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.log_severity_level = 3  # errors only: its warnings are not the artist's business
    try:
        return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime's own pybind error types (InvalidProtobuf, Fail, InvalidGraph, ...)
        detail = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
        raise SsnrbError(f"{path}: not a readable ONNX file ({detail}); export the run again with "
                         f"python -m ssnrb onnx RUN")


def open_network(path: os.PathLike | str, kind: str = "generator", methods=GENERATOR_METHODS,
                 threads: int = 0) -> OnnxNetwork:
    """Open and check an SSNRB ONNX file of ``kind`` whose method is one of ``methods``.

    threads: onnxruntime's intra-op threads (0 = its default, all cores).
    """
    path = Path(path)
    if not path.is_file():
        raise SsnrbError(f"{path}: ONNX file not found")
    session = _session(path, threads)
    metadata = dict(session.get_modelmeta().custom_metadata_map)
    if metadata.get("ssnrb.schema") != run_folder.ONNX_SCHEMA:
        raise SsnrbError(f"{path}: an ONNX model without SSNRB metadata (not written by `ssnrb onnx`); export the "
                         f"run with python -m ssnrb onnx RUN")
    if metadata.get("ssnrb.version") != str(run_folder.ONNX_VERSION):
        raise SsnrbError(f"{path}: SSNRB ONNX format version {metadata.get('ssnrb.version')!r}, this SSNRB reads "
                         f"version {run_folder.ONNX_VERSION}; export the run again with this version")
    missing = [key for key in run_folder.ONNX_KEYS if key not in metadata]
    if missing:
        raise SsnrbError(f"{path}: SSNRB metadata lacks {', '.join(missing)}; export the run again")
    found_kind, method = metadata["ssnrb.kind"], metadata["ssnrb.method"]
    if found_kind != kind:
        raise SsnrbError(f"{path}: holds a {found_kind} network, not a {kind}")
    if method not in methods:
        raise SsnrbError(f"{path}: a {method!r} {kind}, but this needs one of {', '.join(methods)}")
    try:
        config, inputs, outputs = (json.loads(metadata[key]) for key in ("ssnrb.config", "ssnrb.inputs",
                                                                         "ssnrb.outputs"))
        step = int(metadata["ssnrb.step"])
    except (ValueError, RecursionError):
        raise SsnrbError(f"{path}: damaged SSNRB metadata (not JSON); export the run again")
    graph_inputs = [node.name for node in session.get_inputs()]
    if graph_inputs != list(inputs) or [node.name for node in session.get_outputs()] != list(outputs):
        raise SsnrbError(f"{path}: its graph's inputs {graph_inputs} do not match its metadata {list(inputs)}; "
                         f"export the run again")
    return OnnxNetwork(path=path, session=session, kind=found_kind, method=method, step=step,
                       weights_sha256=metadata["ssnrb.weights_sha256"], config=config, inputs=inputs,
                       outputs=outputs)


def open_run_generator(run_dir: os.PathLike | str, threads: int = 0) -> OnnxNetwork:
    """RUN/generator.onnx, checked against the checkpoint the run ships (its latest, or the gate's choice) when
    the run still has one."""
    run_dir = Path(run_dir)
    path = run_folder.onnx_path(run_dir, "generator")
    shipped = run_folder.shipped_checkpoint(run_dir)
    checkpoints = [shipped] if shipped is not None else []
    if not path.is_file():
        if checkpoints:
            raise SsnrbError(f"{path} not found: this run was trained but not exported; run python -m ssnrb onnx "
                             f"{run_dir} in the trainer Python (a Bake does it after training)")
        raise SsnrbError(f"{run_dir}: no trained network here ({path.name} not found); Bake first")
    network = open_network(path, "generator", threads=threads)
    if checkpoints:
        latest = run_folder.read_checkpoint_config(checkpoints[-1])
        if (latest.get("files") or {}).get("weights", {}).get("sha256") != network.weights_sha256:
            raise SsnrbError(f"{path} holds step {network.step} but the run ships {checkpoints[-1]} (step "
                             f"{latest.get('step')}); export it again with python -m ssnrb onnx {run_dir} (a Bake "
                             f"does it after training)")
    if "prior" in network.inputs and network.bounds is None:
        raise SsnrbError(f"{path}: this B adds its offset to the analytic refraction prior, but its config has no "
                         f"scene bounds, which the prior needs; export the run again")
    return network


def needs_prior(network: OnnxNetwork) -> bool:
    """A B trained with --base analytic: its ONNX takes the analytic prior (analytic_prior.prior_channels)."""
    return "prior" in network.inputs


def packs_glass(network: OnnxNetwork) -> bool:
    """A B that packs its glass layers into slots (ml/models/blocks.glass_slots): the preview may pack first."""
    return bool((network.config.get("model") or {}).get("glass_slots"))


def takes_a_layer_per_object(network: OnnxNetwork) -> bool:
    """A B whose per-layer net runs once per glass object (no packing): it must get one glass layer per object, not
    depth peels. A B of size none (the prior alone) reads no glass layer at all."""
    return not packs_glass(network) and (network.config.get("model") or {}).get("size") != "none"


def prior_of(network: OnnxNetwork, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """(1, PRIOR_CHANNELS, H, W): the analytic prior of one frame, in the scene box the network was trained in."""
    return prior_and_stand_in(network, inputs)[0]


def prior_and_stand_in(network: OnnxNetwork, inputs: dict[str, np.ndarray],
                       tables: "analytic_prior.FrameTables | None" = None, leaving_rays: bool = False
                       ) -> tuple[np.ndarray, np.ndarray]:
    """prior_of's array and (1, 3, H, W) world: the prior's landing point, its stand-in where it failed
    (analytic_prior.prior_channels_and_stand_in; with ``leaving_rays`` (1, 9, H, W), the rays that left the glass
    too), from one trace, on the sample grid a frame of this size takes (analytic_prior.trace_every_for);
    ``tables``: the frame's, where the caller keeps them for its other traces."""
    if network.bounds is None:
        raise SsnrbError(f"{network.path}: the analytic prior needs the scene bounds, which its config lacks")
    every = analytic_prior.trace_every_for(*inputs["glass_mask"].shape[-2:])
    return analytic_prior.prior_channels_and_stand_in(inputs, network.bounds, tables=tables, trace_every=every,
                                                      leaving_rays=leaving_rays)


def trained_resolution(network: OnnxNetwork) -> int:
    """The export resolution B was trained at (0 where its config does not say)."""
    return int((network.config.get("dataset") or {}).get("resolution") or 0)


def offset_base(network: OnnxNetwork, opaque: np.ndarray, prior: np.ndarray | None) -> np.ndarray | None:
    """(N, 3, H, W) normalised: the point an ssnrb B adds its offset to (the prior's landing point on the analytic
    base, the opaque point at the pixel on the opaque base), None for a B without one."""
    model = network.config.get("model") or {}
    if network.method != "ssnrb":
        return None
    if model.get("base") == "analytic" and prior is not None:
        return prior[:, PRIOR_POSITION]
    if model.get("base") == "opaque":
        return opaque[:, OPAQUE_POSITION]
    return None


def predict_rbuffer(network: OnnxNetwork, inputs: dict[str, np.ndarray], object_textures: list | None = None,
                    prior: np.ndarray | None = None, screen: np.ndarray | None = None, factor: int = 1) -> dict:
    """B's R-buffer of one frame from generator_inputs' arrays: run the ONNX B, then project and look up.

    A B on the analytic base also takes ``prior`` (prior_of's array; computed here when not given),
    returned as the result's ``prior`` (PRIOR_CHANNELS, H, W). ``screen``: the image looked up
    (numpy_rbuffer.rbuffer_from_output; default the frame's albedo screen texture). ``factor``: B runs on every
    factor-th pixel (image_space/upsample.py) and its offset from its base, upsampled inside the glass, is added to
    the full-resolution base (the prior stays at full resolution: it is not smooth enough to upsample); a B without
    a base runs at full resolution. The result also holds the ``factor`` used and the ``milliseconds`` of each stage.
    """
    glass = inputs["glass"]
    if "glass_slot" in inputs and takes_a_layer_per_object(network):  # depth peels, unpacked for a per-object B
        glass = per_object(glass, inputs["glass_slot"], int(inputs["glass_objects"]))
    feed = {"opaque": inputs["opaque"][None], "glass": glass[None]}
    if needs_prior(network):
        feed["prior"] = prior_of(network, inputs) if prior is None else prior
    base = offset_base(network, feed["opaque"], feed.get("prior"))
    factor = factor if base is not None else 1
    low = {name: upsample.point_sampled(value, factor) for name, value in feed.items()}
    milliseconds = {}
    start = time.perf_counter()
    if packs_glass(network):  # as many slots as overlap: the graph would pack them to as many (and no fewer)
        low["glass"] = glass_slots(low["glass"])
    output = network.run(low)["output"]
    milliseconds["B"] = (time.perf_counter() - start) * 1e3
    if factor > 1:
        start = time.perf_counter()
        offset = output[:, :3] - upsample.point_sampled(base, factor)
        glass = inputs["glass_mask"][None, 0] > 0.5
        if offset.any():  # B of size none is its base exactly
            offset = upsample.guided_upsample(offset, upsample.GlassGuide(feed["glass"]), factor, where=glass)
            output = base + offset
        else:
            output = base.copy()
        milliseconds["upsampling"] = (time.perf_counter() - start) * 1e3
    start = time.perf_counter()
    result = numpy_rbuffer.rbuffer_from_output(network.method, output[0], inputs, network.bounds, object_textures,
                                               screen)
    milliseconds["projection + lookup"] = (time.perf_counter() - start) * 1e3
    if "prior" in feed:
        result["prior"] = feed["prior"][0]
    result["factor"], result["milliseconds"] = factor, milliseconds
    return result
