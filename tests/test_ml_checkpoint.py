"""Checkpoints: safetensors + JSON round trip; another method, schema, dataset or a pickle is refused."""

import json

import pytest
import torch

from ssnrb.errors import SsnrbError
from ssnrb.formats import contract
from ssnrb.ml.models.checkpoint import list_checkpoints, load_checkpoint, prune_checkpoints, save_checkpoint
from ssnrb.ml.models.generator import GeneratorConfig, RBufferGenerator

RUN_CONFIG = {"dataset": {"schema_version": contract.SCHEMA_VERSION, "content_hash": "abc123"},
              "train": {"seed": 0}}


def _trained_a_little(method="ssnrb"):
    torch.manual_seed(0)
    model = RBufferGenerator(GeneratorConfig.for_size(method, "xs", num_objects=2,
                                                      bounds={"min": [-1, -1, 0], "max": [1, 1, 2]}))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    opaque, glass = torch.randn(1, 14, 8, 8), torch.rand(1, 2, 17, 8, 8)
    model(opaque, glass).square().mean().backward()
    optimizer.step()
    return model, optimizer


@pytest.fixture
def checkpoint(tmp_path):
    model, optimizer = _trained_a_little()
    path = save_checkpoint(tmp_path / "run", model, optimizer, 7, RUN_CONFIG, {"torch": [1, 2]})
    return path, model, optimizer


def test_round_trip_restores_weights_optimizer_and_config(checkpoint):
    path, model, optimizer = checkpoint
    loaded, config, optimizer_state = load_checkpoint(path.parent, method="ssnrb", size="xs", dataset_hash="abc123")
    assert config["step"] == 7 and config["rng"] == {"torch": [1, 2]}
    for name, tensor in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor)
    fresh = torch.optim.AdamW(loaded.parameters(), lr=1e-3)
    fresh.load_state_dict(optimizer_state)
    original = optimizer.state_dict()["state"]
    for key, state in fresh.state_dict()["state"].items():
        assert torch.equal(state["exp_avg"], original[key]["exp_avg"])
        assert torch.equal(state["step"], original[key]["step"])
    assert loaded.config.bounds == {"min": [-1, -1, 0], "max": [1, 1, 2]}


def test_another_method_size_or_dataset_is_refused(checkpoint):
    path = checkpoint[0]
    with pytest.raises(SsnrbError, match="a 'ssnrb' checkpoint, not 'uv'"):
        load_checkpoint(path, method="uv")
    with pytest.raises(SsnrbError, match="size 'xs' model, not 'm'"):
        load_checkpoint(path, size="m")
    with pytest.raises(SsnrbError, match="another dataset"):
        load_checkpoint(path, dataset_hash="other")


def test_another_schema_is_refused(checkpoint):
    path = checkpoint[0]
    config = json.loads(path.read_text())
    config["dataset"]["schema_version"] = contract.SCHEMA_VERSION + 1
    path.write_text(json.dumps(config))
    with pytest.raises(SsnrbError, match="dataset schema version"):
        load_checkpoint(path)
    config["dataset"]["schema_version"] = contract.SCHEMA_VERSION
    config["version"] = 99
    path.write_text(json.dumps(config))
    with pytest.raises(SsnrbError, match="checkpoint format version 99"):
        load_checkpoint(path)


def test_pickle_files_are_never_loaded(checkpoint, tmp_path):
    path, model, _ = checkpoint
    pickled = tmp_path / "model.pt"
    torch.save(model.state_dict(), pickled)
    with pytest.raises(SsnrbError, match="not a safetensors file"):
        load_checkpoint(pickled)
    weights = path.with_suffix(".safetensors")
    weights.write_bytes(pickled.read_bytes())  # a pickle smuggled in under the right name
    with pytest.raises(SsnrbError, match="not a safetensors file"):
        load_checkpoint(path)


def test_changed_weights_are_detected_and_pruning_keeps_the_newest(checkpoint):
    path, model, optimizer = checkpoint
    for step in (8, 9, 10):
        save_checkpoint(path.parent, model, optimizer, step, RUN_CONFIG)
    prune_checkpoints(path.parent, keep=2)
    assert [p.name for p in list_checkpoints(path.parent)] == ["step_0000009.json", "step_0000010.json"]
    other, _ = _trained_a_little("screen")
    from safetensors.torch import save_file

    save_file(dict(other.state_dict()), str(path.parent / "step_0000010.safetensors"))
    with pytest.raises(SsnrbError, match="does not match its checkpoint config"):
        load_checkpoint(path.parent)


def test_checkpoint_files_follow_the_umask(checkpoint):
    # A run on a shared farm disk must be readable by the other jobs like the dataset is.
    path = checkpoint[0]
    expected = 0o666 & ~contract._umask()
    weights = list(path.parent.glob("*.safetensors"))
    assert weights and {f.stat().st_mode & 0o777 for f in [path, *weights]} == {expected}


@pytest.mark.parametrize("text", ["[" * 100000 + "]" * 100000, '{"schema": ' + "9" * 5000 + "}", "\xff\xfe"])
def test_a_damaged_config_is_a_clear_error(checkpoint, text):
    path = checkpoint[0]
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(SsnrbError, match="not valid JSON"):
        load_checkpoint(path)
