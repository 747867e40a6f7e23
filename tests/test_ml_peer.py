"""The CrystalNet-like peer generator (ml/models/peer.py) and the ``architecture`` field of B's config."""

import json

import pytest
import torch

from synthetic_dataset import write_synthetic_dataset
from ssnrb.errors import SsnrbError
from ssnrb.ml.models.checkpoint import load_generator, read_checkpoint_config
from ssnrb.ml.models.generator import GeneratorConfig, RBufferGenerator
from ssnrb.ml.models.build import build_generator
from ssnrb.ml.models.blocks import RBufferNetwork, parameter_count
from ssnrb.ml.models.peer import CrystalNetGenerator, auxiliary_loss
from ssnrb.formats.run_folder import read_log
from ssnrb.ml.train.train_generator import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(batch=2, layers=2, size=16):
    config = GeneratorConfig.for_size("uv", "xs", num_objects=3)
    opaque = torch.rand(batch, config.opaque_channels, size, size)
    glass = torch.rand(batch, layers, config.glass_channels, size, size)
    return opaque, glass


def test_the_peer_has_the_uv_heads_layout_and_a_training_only_position_decoder():
    config = GeneratorConfig.for_size("uv", "xs", num_objects=3, architecture="crystalnet")
    peer = build_generator(config)
    assert isinstance(peer, CrystalNetGenerator) and isinstance(peer, RBufferNetwork)
    opaque, glass = _inputs()
    peer.train()
    output = peer(opaque, glass)
    assert output.shape == (2, 2 + 3 + 1, 16, 16)  # UV + (objects + background) logits, as method uv
    assert peer.auxiliary_position.shape == (2, 3, 16, 16)
    peer.eval()
    with torch.no_grad():
        assert peer(opaque, glass).shape == output.shape
    assert peer.auxiliary_position is None
    # the glass layers are summed: their order does not matter
    with torch.no_grad():
        assert torch.allclose(peer(opaque, glass), peer(opaque, glass.flip(1)), atol=1e-5)


def test_at_size_m_the_peer_has_crystalnets_widths():
    peer = build_generator(GeneratorConfig.for_size("uv", "m", num_objects=6, architecture="crystalnet"))
    glassnet = build_generator(GeneratorConfig.for_size("uv", "m", num_objects=6))
    assert peer.layer_net[0].out_channels == 64 and peer.layer_net[2].out_channels == 128
    assert peer.layer_net[4].out_channels == 64 and peer.layer_net[6].out_channels == 32
    assert peer.layer_reduce.out_channels == 16 and peer.encoder[1].out_channels == 8
    # four UNets of base width 32 (one encoder, three decoders) against our two
    assert 1.6 * parameter_count(glassnet) < parameter_count(peer) < 2.5 * parameter_count(glassnet)


def test_only_uv_and_known_architectures():
    with pytest.raises(SsnrbError, match="--method uv"):
        build_generator(GeneratorConfig.for_size("ssnrb", "xs", architecture="crystalnet"))
    with pytest.raises(SsnrbError, match="unknown generator architecture"):
        build_generator(GeneratorConfig.for_size("uv", "xs", architecture="resnet"))


def test_a_config_without_the_field_is_glassnet():
    old = GeneratorConfig.for_size("uv", "xs", num_objects=2).as_dict()
    del old["architecture"]
    model = build_generator(GeneratorConfig(**old))
    assert type(model) is RBufferGenerator and model.config.architecture == "glassnet"


def test_training_saves_the_architecture_and_loading_rebuilds_the_peer(tmp_path):
    dataset = tmp_path / "data"
    write_synthetic_dataset(dataset, frames=10, resolution=16, texture_scale=2)
    run = tmp_path / "peer"
    train(dataset, method="uv", size="xs", steps=30, out_dir=run, device="cpu", lr=3e-3, progress=False,
          val_every=100, architecture="crystalnet")
    config = read_checkpoint_config(run)
    assert config["model"]["architecture"] == "crystalnet"
    log = [e for e in read_log(run) if e.get("split") == "train"]
    assert all("position_l1" in e for e in log)  # the third decoder is trained
    assert log[-1]["position_l1"] < log[0]["position_l1"]
    model = load_generator(run)
    assert isinstance(model, CrystalNetGenerator)
    with pytest.raises(SsnrbError, match="crystalnet run"):  # resuming under another architecture
        train(dataset, method="uv", size="xs", steps=31, out_dir=run, resume=True, device="cpu", progress=False)

    # an old checkpoint (no architecture field) loads as the GlassNet layout
    train(dataset, method="uv", size="xs", steps=2, out_dir=tmp_path / "old", device="cpu", progress=False)
    path = read_checkpoint_config(tmp_path / "old")["_path"]
    saved = json.loads(open(path, encoding="utf-8").read())
    del saved["model"]["architecture"]
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(saved, handle)
    assert type(load_generator(tmp_path / "old")) is RBufferGenerator


def test_the_auxiliary_loss_is_zero_for_other_models():
    frames_free = {"target_position": torch.zeros(1, 3, 4, 4)}
    model = build_generator(GeneratorConfig.for_size("uv", "xs", num_objects=1))
    assert auxiliary_loss(model, frames_free, None) == (0.0, {})
