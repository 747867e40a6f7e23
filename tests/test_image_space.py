"""The analytic prior is written once (image_space/analytic_prior.py) and both sides run it.

tests/test_analytic.py holds the prior against a mesh ray tracer and exact sphere tracers
through the trainer's entry (ml/refraction/analytic.py). Here: the trainer's tensors and the
Blender preview's arrays of the same frame get the same channels (so B sees at run time the
prior it was trained on), one frame is a batch of one, degenerate buffers raise no numpy
warning, a large frame traced on a sample grid keeps the exact tracer's answer, and no second
implementation of the tracer exists anywhere in the package.
"""

import ast

import numpy as np
import pytest
import torch
from conftest import REPO
from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from test_analytic import SYNTHETIC_BOUNDS, _sphere_frame

from ssnrb.formats import contract
from ssnrb.formats.frames import GLASS_INPUT_LAYOUT, SceneBounds, generator_inputs, layout_slice, load_frame
from ssnrb.formats.refraction_prior import PRIOR_CHANNELS, REASON_OK
from ssnrb.image_space import analytic_prior
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.refraction import analytic as tensor_analytic
from ssnrb.ml.refraction import prior as tensor_prior

# the tracer's working parts: a module defining any of these implements the prior
TRACER_NAMES = {"march", "refine", "find_exit", "exit_layer", "bounce_inside", "frustum_interval"}


def test_the_trainer_and_the_preview_get_the_same_prior(synthetic_dataset):
    """RefractionFrames' batch (training) and generator_inputs of each frame (the preview) -> equal channels."""
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch(range(len(frames)))
    trained_on = tensor_prior.prior_channels(batch, frames.bounds)
    assert isinstance(trained_on, torch.Tensor) and trained_on.shape[1] == PRIOR_CHANNELS
    manifest = contract.read_manifest(synthetic_dataset)
    bounds = SceneBounds.from_manifest(manifest)
    for position, index in enumerate(frames.frame_indices):
        inputs = generator_inputs(load_frame(synthetic_dataset, index, manifest), len(manifest["glass"]), bounds)
        previewed = analytic_prior.prior_channels(inputs, bounds)[0]
        assert np.array_equal(previewed, trained_on[position].numpy()), f"frame {index}"
    traced = tensor_analytic.analytic_refraction(batch, frames.bounds)
    assert traced["position"].dtype == torch.float32 and traced["reason"].dtype == torch.int64
    assert traced["valid"].dtype == torch.bool and traced["position"].shape == (len(frames), 3) + batch["opaque"].shape[-2:]
    glass = batch["glass_mask"] > 0.5
    assert glass.sum() > 50 and 0.5 < float(traced["valid"][glass].float().mean()) < 1.0


def test_a_double_batch_gives_the_float32_prior(synthetic_dataset):
    """The trainer's entry takes any float tensors: the prior runs in float32 whatever the batch's dtype."""
    frames = RefractionFrames(synthetic_dataset, "train")
    batch = frames.batch([0, 1])
    double = {k: (v.double() if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in batch.items()}
    assert torch.equal(tensor_prior.prior_channels(double, frames.bounds), tensor_prior.prior_channels(batch, frames.bounds))


def test_one_frame_of_generator_inputs_is_a_batch_of_one(synthetic_dataset):
    """What the Blender preview passes: generator_inputs' arrays of one frame, no batch axis."""
    manifest = contract.read_manifest(synthetic_dataset)
    bounds = SceneBounds.from_manifest(manifest)
    inputs = generator_inputs(load_frame(synthetic_dataset, 3, manifest), len(manifest["glass"]), bounds)
    alone = analytic_prior.prior_channels(inputs, bounds)
    batched = analytic_prior.prior_channels({k: v[None] for k, v in inputs.items()}, bounds)
    assert alone.shape == (1, PRIOR_CHANNELS) + inputs["opaque"].shape[-2:]
    assert np.array_equal(alone, batched)


def test_degenerate_buffers_raise_no_numpy_warning():
    """Zero normals and glass coinciding with the opaque surface: no NaN and no floating-point warning
    (a division by zero or an invalid value would raise here)."""
    state = {"eye": [3.0, -3.5, 2.5], "target": [0.0, 0.0, 0.5], "spheres": [(0.0, 0.0, 0.75, 0.62, 1.5)]}
    inputs = generator_inputs(_sphere_frame(state), 1, SYNTHETIC_BOUNDS)
    inputs["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "front.normal")] = 0.0
    inputs["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "back.position")] = \
        inputs["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "front.position")]
    with np.errstate(all="raise"):
        prior = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS)
        channels = analytic_prior.prior_channels(inputs, SYNTHETIC_BOUNDS)
    assert np.isfinite(prior["position"]).all() and np.isfinite(channels).all()
    assert np.array_equal(prior["valid"], prior["reason"] == REASON_OK)


def _tracer_definitions():
    """(module path, name) of every function or method named like a part of the tracer."""
    found = []
    for path in sorted(REPO.rglob("*.py")):
        relative = path.relative_to(REPO)
        if relative.parts[0] in {".venv", ".venv-blender45", "tests", "wheels", "build", "dist"} or \
                "work" in relative.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and node.name in TRACER_NAMES:
                found.append((relative.as_posix(), node.name))
    return found


def test_the_prior_is_implemented_once():
    """No twin: the tracer's parts are defined in image_space/analytic_prior.py and nowhere else."""
    places = {path for path, _ in _tracer_definitions()}
    assert places == {"image_space/analytic_prior.py"}
    assert {name for _, name in _tracer_definitions()} == TRACER_NAMES


def test_the_twin_check_sees_a_second_implementation(tmp_path, monkeypatch):
    """The check above fails on a planted copy of the march (it reads the files, not the imports)."""
    import conftest

    (tmp_path / "image_space").mkdir()
    source = (REPO / "image_space" / "analytic_prior.py").read_text(encoding="utf-8")
    (tmp_path / "image_space" / "analytic_prior.py").write_text(source, encoding="utf-8")
    (tmp_path / "ml").mkdir()
    (tmp_path / "ml" / "copy.py").write_text("class Tracer:\n    def march(self):\n        pass\n", encoding="utf-8")
    monkeypatch.setattr(conftest, "REPO", tmp_path)
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    with pytest.raises(AssertionError):
        test_the_prior_is_implemented_once()


def test_slices_on_threads_give_the_one_thread_answer(synthetic_dataset, monkeypatch):
    """The glass pixels traced in slices on threads: the positions and reasons of one whole-frame call, bit for
    bit (each ray's refinement stops on its own convergence, not on its slice's)."""
    frames = RefractionFrames(synthetic_dataset, "train")
    arrays = tensor_analytic.as_arrays(frames.batch(range(4)))
    whole = analytic_prior.analytic_refraction(arrays, frames.bounds, threads=1)
    monkeypatch.setattr(analytic_prior, "RAYS_PER_TASK", 37)  # many uneven slices
    sliced = analytic_prior.analytic_refraction(arrays, frames.bounds, threads=2)
    assert np.array_equal(sliced["reason"], whole["reason"])
    assert np.array_equal(sliced["position"], whole["position"])


def test_one_frames_tables_serve_the_prior_and_the_mirrored_rays(synthetic_dataset):
    """FrameTables (the preview builds them once for the prior and for its mirrored rays) give what separate
    builds give, bit for bit; tables of another frame or scene box are refused, not traced with."""
    manifest = contract.read_manifest(synthetic_dataset)
    bounds = SceneBounds.from_manifest(manifest)
    inputs = generator_inputs(load_frame(synthetic_dataset, 3, manifest), len(manifest["glass"]), bounds)
    tables = analytic_prior.FrameTables(inputs, bounds)
    for shared, alone in zip(analytic_prior.prior_channels_and_stand_in(inputs, bounds, tables=tables),
                             analytic_prior.prior_channels_and_stand_in(inputs, bounds)):
        assert np.array_equal(shared, alone)
    rng = np.random.default_rng(0)
    origins = rng.uniform(-0.5, 0.5, (500, 3)).astype(np.float32) + np.float32([0.0, 0.0, 1.0])
    directions = rng.normal(size=(500, 3)).astype(np.float32)
    shared = analytic_prior.opaque_marcher(inputs, bounds, tables=tables)(origins, directions)
    alone = analytic_prior.opaque_marcher(inputs, bounds)(origins, directions)
    assert shared[0].any() and np.array_equal(shared[0], alone[0]) and np.array_equal(shared[1], alone[1])
    other = generator_inputs(load_frame(synthetic_dataset, 4, manifest), len(manifest["glass"]), bounds)
    with pytest.raises(ValueError, match="other inputs"):
        analytic_prior.prior_channels(other, bounds, tables=tables)
    wider = SceneBounds(tuple(x - 1 for x in bounds.low), bounds.high)
    with pytest.raises(ValueError, match="scene box"):
        analytic_prior.opaque_marcher(inputs, wider, tables=tables)


def test_a_large_frame_traced_on_a_sample_grid_keeps_the_exact_tracers_answer(monkeypatch):
    """A frame whose larger side is 1280 px or more is traced on every k-th row and column (trace_every_for); its other
    glass pixels
    take their four samples' mix where those ended alike, close together on screen, else are traced themselves.
    Against tests/synthetic_dataset.py's exact sphere tracer, 960x540, k = 3: as many pixels within 1e-2 as every
    pixel traced, less 0.4 % (measured 0.9909 against 0.9920); the sample grid's own pixels answer as in the full
    trace, bit for bit. Broken: mixing the samples however far apart they land (0.936)."""
    from synthetic_dataset import frame_state, render_frame

    from ssnrb.formats.frames import CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY

    width, height, every = 960, 540, 3
    assert analytic_prior.trace_every_for(height, width) == 1 and analytic_prior.trace_every_for(1080, 1920) == 3
    channels, screen, meta, _ = render_frame(frame_state(0, 0), width, 1, height=height)
    frame = {**channels, **screen, CAMERA_VIEW_KEY: np.asarray(meta["camera"]["view"]),
             CAMERA_PROJECTION_KEY: np.asarray(meta["camera"]["projection"])}
    inputs = generator_inputs(frame, 2, SYNTHETIC_BOUNDS)
    tables = analytic_prior.FrameTables(inputs, SYNTHETIC_BOUNDS)
    target = np.stack([channels[f"target.position.{c}"] for c in "xyz"])
    glass = (inputs["glass_mask"][0] > 0.5) & (channels["target.valid"] > 0.5)

    def within(traced):
        both = glass & traced["valid"][0, 0]
        return float(np.mean(np.linalg.norm(traced["position"][0] - target, axis=0)[both] < 1e-2)), int(both.sum())

    full = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS, tables=tables)
    sampled = analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS, tables=tables, trace_every=every)
    (exact, pixels), (on_grid, _) = within(full), within(sampled)
    print(f"every pixel traced {exact:.4f}, on a grid of spacing {every} {on_grid:.4f} of {pixels}")
    assert pixels > 30000 and exact > 0.99 and on_grid >= exact - 0.004
    grid = np.s_[..., ::every, ::every]
    assert np.array_equal(sampled["position"][grid], full["position"][grid])
    assert np.array_equal(sampled["reason"][grid], full["reason"][grid])
    assert np.mean(sampled["reason"] == full["reason"]) > 0.999
    monkeypatch.setattr(analytic_prior, "SAMPLE_SPREAD", np.inf)
    broken, _ = within(analytic_prior.analytic_refraction(inputs, SYNTHETIC_BOUNDS, tables=tables, trace_every=every))
    print(f"  broken (samples mixed however far apart): {broken:.4f}")
    assert broken < exact - 0.03
