"""B in the GlassNet layout: permutation invariance, any number of layers, heads by method."""

import pytest
import torch

from ssnrb.errors import SsnrbError
from ssnrb.formats.frames import GLASS_CHANNELS, GLASS_INPUT_LAYOUT, OPAQUE_CHANNELS, OPAQUE_INPUT_LAYOUT, layout_slice
from ssnrb.ml.models.generator import SIZES, GeneratorConfig, RBufferGenerator
from ssnrb.ml.models.blocks import parameter_count


def _inputs(batch=2, layers=3, height=16, width=16, seed=0):
    generator = torch.Generator().manual_seed(seed)
    opaque = torch.randn(batch, OPAQUE_CHANNELS, height, width, generator=generator)
    glass = torch.randn(batch, layers, GLASS_CHANNELS, height, width, generator=generator)
    coverage = (torch.rand(batch, layers, 1, height, width, generator=generator) > 0.4).float()
    glass[:, :, layout_slice(GLASS_INPUT_LAYOUT, "coverage")] = coverage
    return opaque, glass


def _model(method="ssnrb", size="xs", **kwargs):
    torch.manual_seed(0)
    return RBufferGenerator(GeneratorConfig.for_size(method, size, **kwargs)).eval()


@pytest.mark.parametrize("size", ["xs", "s"])
def test_shuffling_glass_layers_leaves_the_output_unchanged(size):
    model = _random_head(_model(size=size))
    opaque, glass = _inputs(layers=3)
    with torch.no_grad():
        reference = model(opaque, glass)
        for order in ([2, 0, 1], [1, 2, 0], [2, 1, 0]):
            shuffled = model(opaque, glass[:, order])
            assert float((shuffled - reference).abs().max()) < 1e-5
    assert float(reference.std()) > 0  # not a constant network


def _random_head(model):
    """A fresh B's offset rows are zero (it starts at its base); a random head lets the inputs show."""
    with torch.no_grad():
        torch.nn.init.normal_(model.head[-1].weight, std=0.2, generator=torch.Generator().manual_seed(1))
    return model


def test_a_fresh_b_starts_at_its_base_exactly():
    """ssnrb and hybrid on the opaque base: the world position straight behind the glass, whatever the draw."""
    opaque, glass = _inputs(layers=2)
    position = opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, "position")]
    for method in ("ssnrb", "hybrid"):
        for seed in (0, 1):
            torch.manual_seed(seed)
            model = RBufferGenerator(GeneratorConfig.for_size(method, "xs", num_objects=2)).eval()
            with torch.no_grad():
                output = model(opaque, glass)
            assert torch.equal(output[:, :3], position), (method, seed)
            if method == "hybrid":  # its UV and object rows keep their random draw
                assert float(output[:, 3:].std()) > 0


def test_runs_with_one_two_and_three_layers_and_empty_slots_add_nothing():
    model = _random_head(_model())
    opaque, glass = _inputs(layers=3)
    with torch.no_grad():
        outputs = [model(opaque, glass[:, :count]) for count in (1, 2, 3)]
        assert all(tuple(o.shape) == (2, 3, 16, 16) for o in outputs)
        assert float((outputs[0] - outputs[2]).abs().max()) > 1e-4  # the other layers matter
        empty = torch.zeros_like(glass[:, :1])
        padded = model(opaque, torch.cat([glass[:, :2], empty], dim=1))
        assert float((padded - outputs[1]).abs().max()) < 1e-6


def test_heads_by_method_and_any_image_size():
    opaque, glass = _inputs(layers=2, height=20, width=28)
    with torch.no_grad():
        assert _model("ssnrb", "s")(opaque, glass).shape == (2, 3, 20, 28)
        assert _model("screen")(opaque, glass).shape == (2, 2, 20, 28)
        assert _model("uv", num_objects=4)(opaque, glass).shape == (2, 2 + 5, 20, 28)


def test_sizes_grow_and_bad_configs_are_refused():
    counts = [parameter_count(RBufferGenerator(GeneratorConfig.for_size("ssnrb", size))) for size in SIZES]
    assert counts == sorted(counts) and counts[0] < 50_000
    with pytest.raises(SsnrbError, match="unknown model size"):
        GeneratorConfig.for_size("ssnrb", "xxl")
    with pytest.raises(SsnrbError, match="unknown method"):
        RBufferGenerator(GeneratorConfig(method="normal", width=8, depth=2))
    opaque, glass = _inputs(layers=1)
    with pytest.raises(SsnrbError, match="layers >= 1"):
        _model()(opaque, glass[:, :0])


def test_the_ssnrb_head_is_an_offset_on_the_opaque_position():
    opaque, glass = _inputs(layers=2)
    for base, expected in (("opaque", opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, "position")]),
                           ("none", torch.zeros(2, 3, 16, 16))):
        model = _model(base=base)
        torch.nn.init.zeros_(model.head[-1].weight)
        torch.nn.init.zeros_(model.head[-1].bias)
        with torch.no_grad():
            assert torch.allclose(model(opaque, glass), expected)
    with pytest.raises(SsnrbError, match="unknown ssnrb base"):
        _model(base="glass")
