"""ONNX export: onnxruntime matches torch on real frames, any size and layer count; the numpy
R-buffer matches ml/refraction/projection.py and ml/refraction/fallback.py; foreign files are refused by name.

Measured (2 shared CPU cores, 1 thread): the module's training and exports take ~40 s.
"""

import json

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from random_head import save_random_head
from synthetic_dataset import write_synthetic_dataset
from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.formats import run_folder
from ssnrb.formats import contract
from ssnrb.ml.models.checkpoint import load_checkpoint, load_generator, load_renderer
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.refraction.fallback import screen_visibility as torch_screen_visibility
from ssnrb.ml.models.inference import predict_rbuffer as torch_predict_rbuffer
from ssnrb.ml.refraction.references import reference_rbuffer
from ssnrb.ml.deploy.onnx import export_onnx
from ssnrb.ml.models.renderer import renderer_arguments
from ssnrb.ml.refraction.projection import (lookup as torch_lookup, project_to_ndc as torch_project,
    uv_lookup as torch_uv_lookup)
from ssnrb.ml.train.train_generator import train
from ssnrb.ml.train.train_renderer import train_renderer
from ssnrb.ssnrb_addon import numpy_rbuffer
from ssnrb.ml.data.renderer_frames import load_direct
from ssnrb.ssnrb_addon.onnx_inference import open_network, open_run_generator, predict_rbuffer

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=3e-3, progress=False, val_every=1000, log_every=5)
PARITY = 1e-4      # the bound for network outputs
PROJECTION = 1e-5  # numpy W2S and lookups against torch
# (method, architecture): every B the trainer builds
GENERATORS = [("ssnrb", "glassnet"), ("screen", "glassnet"), ("uv", "glassnet"), ("hybrid", "glassnet"),
              ("uv", "crystalnet")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("onnx") / "dataset"
    write_synthetic_dataset(folder, frames=20, resolution=24, texture_scale=2)  # two glass spheres
    return folder


@pytest.fixture(scope="module")
def frames(dataset):
    return RefractionFrames(dataset, "train", cache=False)


@pytest.fixture(scope="module")
def runs(dataset, tmp_path_factory):
    """Each B trained 30 steps (weights well away from their initialisation), exported to RUN/generator.onnx."""
    root = tmp_path_factory.mktemp("runs")
    trained = {}
    for method, architecture in GENERATORS:
        run = root / f"{method}_{architecture}"
        base = "opaque" if method in ("ssnrb", "hybrid") else "none"  # the plain graphs (the prior's: test_analytic_base)
        train(dataset, method=method, steps=30, out_dir=run, architecture=architecture, base=base, **SETTINGS)
        if method == "hybrid":
            # B starts at the point straight behind the glass, which the screen lookup always sees, and 30 steps
            # leave no fallback pixel to compare: a random head pushes points behind occluders
            save_random_head(run)
        export_onnx(run)
        trained[method, architecture] = run
    return trained


def _session_output(path, **arrays):
    network = open_network(path, kind=onnx_metadata(path)["ssnrb.kind"], threads=1,
                           methods=("ssnrb", "screen", "uv", "hybrid", "glassnet"))
    return network, network.run({k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in arrays.items()})


def onnx_metadata(path) -> dict:
    return {entry.key: entry.value for entry in onnx.load(str(path)).metadata_props}


@pytest.mark.parametrize("method,architecture", GENERATORS)
def test_generator_matches_torch_on_real_frames(runs, frames, method, architecture):
    run = runs[method, architecture]
    model = load_generator(run)
    batch = frames.batch(list(range(len(frames))))  # 16 exported frames, two glass layers
    with torch.no_grad():
        expected = model(batch["opaque"], batch["glass"]).numpy()
    _, outputs = _session_output(run_folder.onnx_path(run), opaque=batch["opaque"], glass=batch["glass"])
    assert outputs["output"].shape == expected.shape
    assert np.abs(outputs["output"] - expected).max() <= PARITY
    assert np.abs(expected).max() > 0.1, "a network whose output is ~0 would pass any tolerance"


@pytest.mark.parametrize("layers", [1, 3])
def test_any_size_and_layer_count_runs(runs, frames, layers):
    """Traced at 21x19 with two layers; a 17x23 crop with one or three layers gives torch's answer."""
    model = load_generator(runs["ssnrb", "glassnet"])
    batch = frames.batch([0, 5])
    opaque, glass = batch["opaque"][..., 3:20, 1:24], batch["glass"][..., 3:20, 1:24]
    glass = glass[:, :1] if layers == 1 else torch.cat([glass, glass.flip(1)[:, :1]], dim=1)
    with torch.no_grad():
        expected = model(opaque, glass).numpy()
    _, outputs = _session_output(run_folder.onnx_path(runs["ssnrb", "glassnet"]), opaque=opaque, glass=glass)
    assert outputs["output"].shape == (2, 3, 17, 23)
    assert np.abs(outputs["output"] - expected).max() <= PARITY


def test_graph_sums_layers_with_a_reduction(runs):
    """The layer sum is ReduceSum over a reshaped axis, not a loop unrolled to the traced count."""
    graph = onnx.load(str(run_folder.onnx_path(runs["ssnrb", "glassnet"]))).graph
    assert "ReduceSum" in {node.op_type for node in graph.node}
    glass = next(i for i in graph.input if i.name == "glass")
    assert [d.dim_param or d.dim_value for d in glass.type.tensor_type.shape.dim] == \
        ["batch", "layers", 17, "height", "width"]


def test_renderer_matches_torch_on_real_frames(dataset, runs, frames, tmp_path):
    for generator in (runs["ssnrb", "glassnet"], None):  # ssnrb's R (R-buffer input) and glassnet (none)
        run = tmp_path / ("r_ssnrb" if generator else "r_glassnet")
        train_renderer(dataset, generator=generator, size="xs", steps=20, out_dir=run, device="cpu",
                       batch_size=4, lr=3e-3, progress=False, val_every=1000)
        path = export_onnx(run)
        assert path == run_folder.onnx_path(run, "renderer")
        model = load_renderer(run)
        batch = frames.batch(list(range(8)))
        batch["direct"] = torch.from_numpy(np.stack([load_direct(dataset, i) for i in frames.frame_indices[:8]]))
        assert model.config.use_direct  # the default: the exported direct-light pass is an input
        arguments = renderer_arguments(model.config, batch, reference_rbuffer("ssnrb", batch) if generator else None)
        assert list(arguments)[-1] == "albedo"  # the factored head (the default) reads the filtered albedo
        with torch.no_grad():
            expected = model(**arguments).numpy()
        network, outputs = _session_output(path, **arguments)
        assert list(network.inputs) == list(arguments)
        assert np.abs(outputs["radiance"] - expected).max() <= PARITY * max(1.0, float(np.abs(expected).max()))
        assert expected.max() > 0.05


def test_metadata_carries_config_and_dataset_hash(runs, dataset):
    run = runs["hybrid", "glassnet"]
    metadata = onnx_metadata(run_folder.onnx_path(run))
    _, config, _ = load_checkpoint(run)
    manifest = contract.read_manifest(dataset)
    assert metadata["ssnrb.schema"] == run_folder.ONNX_SCHEMA and metadata["ssnrb.kind"] == "generator"
    assert metadata["ssnrb.method"] == "hybrid" and metadata["ssnrb.step"] == "31"  # 30 trained, then its random head
    assert metadata["ssnrb.dataset_hash"] == manifest["scene"]["content_hash"]
    assert metadata["ssnrb.weights_sha256"] == config["files"]["weights"]["sha256"]
    saved = json.loads(metadata["ssnrb.config"])
    assert saved["model"] == config["model"] and saved["dataset"]["bounds"] == manifest["bounds"]
    outputs = json.loads(metadata["ssnrb.outputs"])["output"]
    assert outputs["channels"] == [["world_position_normalised", 3], ["uv", 2], ["object_logits", 2]]


# -- the numpy R-buffer against the torch one -------------------------------------------------

def test_numpy_projection_and_lookups_match_torch(frames):
    batch = frames.batch(list(range(len(frames))))
    ndc, in_frustum = torch_project(batch["target_position"], batch["V"], batch["P"])
    texture = torch_lookup(batch["screen"], ndc)
    textures = frames.object_textures()
    uv_texture = torch_uv_lookup(textures, batch["target_uv"], batch["target_object_index"])
    visibility = torch_screen_visibility(batch["target_position"], batch, frames.bounds)
    for i in range(len(frames)):
        frame = {k: v[i].numpy() for k, v in batch.items() if k != "frame_index"}
        got_ndc, got_in = numpy_rbuffer.project_to_ndc(frame["target_position"], frame["V"], frame["P"])
        assert np.abs(got_ndc - ndc[i].numpy()).max() <= PROJECTION
        assert (got_in == in_frustum[i].numpy()).all()
        assert np.abs(numpy_rbuffer.lookup(frame["screen"], ndc[i].numpy()) - texture[i].numpy()).max() <= PROJECTION
        got_uv = numpy_rbuffer.uv_lookup([t.numpy() for t in textures], frame["target_uv"],
                                         frame["target_object_index"])
        assert np.abs(got_uv - uv_texture[i].numpy()).max() <= PROJECTION
        got = numpy_rbuffer.screen_visibility(frame["target_position"], frame, frames.bounds)
        for name in ("offscreen", "occluded", "background"):
            assert (got[name] == visibility[name][i].numpy()).all(), name
    assert float(in_frustum.float().mean()) > 0.5 and float((~in_frustum).sum()) > 0, "both cases occur"


def test_lookup_reads_texel_centres_and_the_border():
    """Independent of torch: NDC of a texel's centre reads that texel; beyond the edge reads the edge."""
    texture = np.arange(2 * 4 * 6, dtype=np.float32).reshape(2, 4, 6)
    column, row = 4, 1
    ndc = np.array([(column + 0.5) / 6 * 2 - 1, 1 - (row + 0.5) / 4 * 2], np.float32).reshape(2, 1, 1)
    assert np.allclose(numpy_rbuffer.lookup(texture, ndc)[:, 0, 0], texture[:, row, column])
    far_right = np.array([3.0, 1 - (row + 0.5) / 4 * 2], np.float32).reshape(2, 1, 1)
    assert np.allclose(numpy_rbuffer.lookup(texture, far_right)[:, 0, 0], texture[:, row, 5])
    between = np.array([(column + 0.0) / 6 * 2 - 1, 1 - (row + 0.5) / 4 * 2], np.float32).reshape(2, 1, 1)
    assert np.allclose(numpy_rbuffer.lookup(texture, between)[:, 0, 0],
                       0.5 * (texture[:, row, column - 1] + texture[:, row, column]))


@pytest.mark.parametrize("method,architecture", GENERATORS)
def test_onnx_rbuffer_matches_the_torch_pipeline(runs, dataset, method, architecture):
    """ONNX B + numpy projection and lookup = ml/models/inference.predict_rbuffer, frame by frame."""
    run = runs[method, architecture]
    model = load_generator(run)
    network = open_run_generator(run, threads=1)
    test = RefractionFrames(dataset, "test", cache=False)
    textures = test.object_textures()
    fallbacks = 0
    for i in range(len(test)):
        tensors = test[i]
        expected = torch_predict_rbuffer(model, tensors, textures)
        arrays = {k: v.numpy() for k, v in tensors.items() if k != "frame_index"}
        got = predict_rbuffer(network, arrays, [t.numpy() for t in textures])
        assert (got["valid"] == expected["valid"].numpy()).all()
        assert np.abs(got["rbuffer_texture"] - expected["rbuffer_texture"].numpy()).max() <= PARITY
        if expected["ndc"] is not None:
            assert np.abs(got["ndc"] - expected["ndc"].numpy()).max() <= PARITY
        if method == "hybrid":
            assert (got["fallback"] == expected["fallback"].numpy()).all()
            fallbacks += int(got["fallback"].sum())
        assert got["valid"].sum() > 0
    assert method != "hybrid" or fallbacks > 0, "the hybrid's UV fallback must be exercised"


# -- refusals -------------------------------------------------------------------------------

def test_an_unchanged_onnx_keeps_its_session_and_a_new_export_gets_a_new_one(dataset, tmp_path):
    """A second preview reuses the loaded network; exporting the run again is seen at once."""
    run = tmp_path / "run"
    train(dataset, method="ssnrb", steps=5, out_dir=run, **SETTINGS)
    export_onnx(run)
    first = open_run_generator(run, threads=1)
    assert open_run_generator(run, threads=1).session is first.session
    assert open_run_generator(run, threads=2).session is not first.session  # another thread count
    train(dataset, method="ssnrb", steps=10, out_dir=run, resume=True, **SETTINGS)
    export_onnx(run)
    newer = open_run_generator(run, threads=1)
    assert newer.session is not first.session and newer.step == 10


def test_corrupt_and_foreign_files_are_refused_by_name(runs, tmp_path):
    noise = tmp_path / "noise.onnx"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(SsnrbError, match="noise.onnx: not a readable ONNX file"):
        open_network(noise)

    foreign = tmp_path / "foreign.onnx"  # a valid ONNX model, not ours: y = relu(x)
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "foreign",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8), str(foreign))
    with pytest.raises(SsnrbError, match="foreign.onnx: an ONNX model without SSNRB metadata"):
        open_network(foreign)

    ssnrb = run_folder.onnx_path(runs["ssnrb", "glassnet"])
    with pytest.raises(SsnrbError, match=r"generator.onnx: a 'ssnrb' generator, but this needs one of uv"):
        open_network(ssnrb, methods=("uv",))
    with pytest.raises(SsnrbError, match="generator.onnx: holds a generator network, not a renderer"):
        open_network(ssnrb, kind="renderer", methods=("ssnrb",))
    with pytest.raises(SsnrbError, match="missing.onnx: ONNX file not found"):
        open_network(tmp_path / "missing.onnx")


def test_run_folder_without_or_with_a_stale_onnx_is_refused(dataset, runs, tmp_path):
    run = tmp_path / "run"
    train(dataset, method="ssnrb", steps=5, out_dir=run, **SETTINGS)
    with pytest.raises(SsnrbError, match="trained but not exported; run python -m ssnrb onnx"):
        open_run_generator(run)
    assert main(["onnx", str(run)]) == 0  # the CLI verb, default --out
    assert open_run_generator(run, threads=1).step == 5
    train(dataset, method="ssnrb", steps=10, out_dir=run, resume=True, **SETTINGS)
    with pytest.raises(SsnrbError, match=r"generator.onnx holds step 5 but the run ships .*step_0000010.json \(step 10\)"):
        open_run_generator(run)
    out = tmp_path / "elsewhere" / "b.onnx"
    assert main(["onnx", str(run), "--out", str(out)]) == 0 and open_network(out, threads=1).step == 10
    assert main(["onnx", str(run), "--out", str(tmp_path / "b.txt")]) == 1  # not a .onnx name
