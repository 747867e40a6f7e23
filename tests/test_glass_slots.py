"""B's glass layers packed into depth peels (ml/models/blocks.glass_slots, image_space/glass_slots.py).

Packing lets B's per-layer net run once per overlapping glass front instead of once per glass
object. Held here: numpy (the Blender side) and torch pack alike; slot 0 is the nearest front;
one layer and objects far apart give B's output of one pass per layer (exactly, and to float
order); an overlap keeps every front (dropping the deepest slot moves B's output); the packing is
free of the layers' order and packing twice changes nothing; the ONNX graph packs as torch does,
for any layer count; training packs above eight objects; configs written before packing keep one pass per layer.
"""

import warnings

import numpy as np
import pytest
import torch
from test_analytic import SYNTHETIC_BOUNDS, _sphere_frame

from ssnrb.formats.frames import GLASS_INPUT_LAYOUT, generator_inputs, layout_slice
from ssnrb.image_space import glass_slots as numpy_slots
from ssnrb.ml.models import blocks
from ssnrb.ml.models.build import build_generator
from ssnrb.ml.models.generator import GeneratorConfig

COVERAGE = layout_slice(GLASS_INPUT_LAYOUT, "coverage")
FRONT = layout_slice(GLASS_INPUT_LAYOUT, "front.position")
VIEW = layout_slice(GLASS_INPUT_LAYOUT, "view_direction")
BOX = {"min": list(SYNTHETIC_BOUNDS.low), "max": list(SYNTHETIC_BOUNDS.high)}


def _inputs(spheres, eye=(0.0, -5.0, 0.9), resolution=48):
    state = {"eye": list(eye), "target": [0.0, 0.0, 0.6], "spheres": spheres}
    return generator_inputs(_sphere_frame(state, resolution=resolution), len(spheres), SYNTHETIC_BOUNDS)


OVERLAPPING = [(0.0, -0.5, 0.7, 0.45, 1.5), (0.1, 0.45, 0.7, 0.45, 1.33)]  # one ball behind the other on screen
APART = [(x, y, 0.25, 0.18, 1.5) for x in (-1.2, 0.0, 1.2) for y in (-1.0, 1.0)]  # six balls, none near another


def _b(glass_slots: bool, seed: int = 0):
    """A B of size xs with every weight drawn at random (a fresh B outputs its base whatever its inputs)."""
    torch.manual_seed(seed)
    config = GeneratorConfig.for_size("ssnrb", "xs", bounds=BOX, glass_slots=glass_slots)
    model = build_generator(config).eval()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    return model


def _run(model, inputs, glass=None):
    glass = inputs["glass"][None] if glass is None else glass
    with torch.no_grad():
        return model(torch.from_numpy(inputs["opaque"])[None], torch.as_tensor(glass)).numpy()


def test_numpy_and_torch_pack_alike_nearest_first():
    inputs = _inputs(OVERLAPPING)
    glass = inputs["glass"][None]
    packed = numpy_slots.glass_slots(glass)
    assert np.array_equal(packed, blocks.glass_slots(torch.from_numpy(glass), COVERAGE).numpy())
    assert np.array_equal(numpy_slots.glass_slots(inputs["glass"]), packed[0])  # one frame, no batch axis
    covered = glass[0, :, COVERAGE.start] > 0
    both = covered.all(0)
    assert packed.shape[1] == 2 and both.sum() > 50  # two fronts overlap on screen
    depth = (packed[0, :, FRONT] * packed[0, :, VIEW]).sum(1)  # grows along each pixel's ray
    assert (depth[0][both] < depth[1][both]).all()
    assert np.array_equal(packed[0, 0, COVERAGE.start] > 0, covered.any(0))  # every glass pixel in slot 0
    assert np.array_equal(packed[0, 1, COVERAGE.start] > 0, both)
    assert not packed[0, 1][:, ~both].any()  # zeros where one front covers
    assert np.array_equal(numpy_slots.glass_slots(packed), packed)  # packing twice changes nothing


def test_one_layer_and_objects_apart_give_one_pass_per_layer():
    one = _inputs(OVERLAPPING[:1])
    assert np.array_equal(_run(_b(True), one), _run(_b(False), one))
    apart = _inputs(APART, eye=(0.0, -4.5, 3.5), resolution=64)
    assert numpy_slots.glass_slots(apart["glass"]).shape[0] == 1  # six objects, one slot
    per_layer, packed = _run(_b(False), apart), _run(_b(True), apart)
    assert float(np.abs(per_layer - packed).max()) < 1e-5
    assert float(np.abs(per_layer - _run(_b(False), apart, apart["glass"][None, :1])).max()) > 1e-3  # all six count


def test_an_overlap_keeps_every_front_in_any_layer_order(monkeypatch):
    inputs = _inputs(OVERLAPPING)
    model = _b(True)
    reference = _run(model, inputs)
    assert np.array_equal(_run(model, inputs, inputs["glass"][None, ::-1].copy()), reference)  # order-free
    assert np.array_equal(_run(model, inputs, numpy_slots.glass_slots(inputs["glass"][None])), reference)
    # a packing that drops the deepest front moves B's output where the two overlap
    original = blocks.glass_slots
    monkeypatch.setattr(blocks, "glass_slots", lambda glass, coverage: original(glass, coverage)[:, :1])
    dropped = _run(model, inputs)
    both = (inputs["glass"][:, COVERAGE.start] > 0).all(0)
    assert float(np.abs(dropped - reference)[0][:, both].max()) > 1e-3


def test_the_onnx_graph_packs_as_torch_for_any_layer_count(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    from ssnrb.ml.deploy.onnx import _dynamic_axes

    model = _b(True)
    names = ["opaque", "glass"]
    example = (torch.rand(1, 14, 21, 19), torch.rand(1, 2, 17, 21, 19))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, example, tmp_path / "b.onnx", dynamo=False, opset_version=17, input_names=names,
                          output_names=["output"], dynamic_axes=_dynamic_axes(names + ["output"]))
    session = ort.InferenceSession(str(tmp_path / "b.onnx"), providers=["CPUExecutionProvider"])
    for inputs in (_inputs(OVERLAPPING), _inputs(APART, eye=(0.0, -4.5, 3.5), resolution=40)):
        feed = {"opaque": inputs["opaque"][None], "glass": inputs["glass"][None]}
        unpacked = session.run(None, feed)[0]
        packed = session.run(None, dict(feed, glass=numpy_slots.glass_slots(feed["glass"])))[0]
        assert float(np.abs(unpacked - _run(model, inputs)).max()) < 1e-5
        assert float(np.abs(packed - unpacked).max()) < 1e-6


def test_training_packs_above_eight_objects_and_old_configs_keep_one_pass_per_layer():
    from ssnrb.ml.train.train_generator import glass_slots_for

    assert [glass_slots_for("auto", count) for count in (1, 5, 8, 9, 50)] == [False, False, False, True, True]
    assert glass_slots_for("peels", 1) and not glass_slots_for("objects", 50)
    packed = GeneratorConfig.for_size("ssnrb", "s", bounds=BOX, glass_slots=True)
    old = {k: v for k, v in packed.as_dict().items() if k != "glass_slots"}
    assert GeneratorConfig(**old).glass_slots is False
