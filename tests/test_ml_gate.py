"""The bake's gate: a run ships the trained B only where it beats B without a network (the prior alone, and
refraction ignored) on val; size none is the prior alone, no training, and exports as such."""

import json

import numpy as np
import pytest

from random_head import save_random_head
from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.cli import main
from ssnrb.formats.run_folder import SHIPPED_NAME, list_checkpoints, read_checkpoint_config, shipped_checkpoint
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.eval.rbuffer_metrics import evaluate_split
from ssnrb.ml.models.checkpoint import load_generator
from ssnrb.ml.models.generator import BaseOnlyGenerator
from ssnrb.ml.refraction.prior import PRIOR_POSITION, FramesWithPrior
from ssnrb.ml.train import gate

TRAIN = ["--size", "xs", "--steps", "10", "--device", "cpu", "--batch-size", "2"]


def _val_albedo(checkpoint, dataset) -> float:
    """The candidate's val albedo L1, measured here from its checkpoint alone."""
    model = load_generator(checkpoint)
    frames = RefractionFrames(dataset, "val")
    return evaluate_split(model, FramesWithPrior(frames) if model.config.base == "analytic" else frames)["albedo_l1"]


def assert_never_worse(record: dict, run, dataset) -> None:
    """What the gate promises: the checkpoint the run stands for scores, on val, no worse than any candidate."""
    shipped = _val_albedo(run, dataset)
    for candidate in record["candidates"]:
        assert shipped <= _val_albedo(run / candidate["checkpoint"], dataset) * (1 + gate.TIE_TOLERANCE), (
            candidate["name"], record["shipped"])


def test_choose_takes_the_lowest_and_a_network_free_one_on_a_tie_with_weights():
    candidates = [{"name": "straight", "albedo_l1": 0.2}, {"name": "prior", "albedo_l1": 0.1},
                  {"name": "trained", "albedo_l1": 0.08}]
    assert gate.choose(candidates)["name"] == "trained"
    candidates[2]["albedo_l1"] = 0.1 * (1 + gate.TIE_TOLERANCE / 2)  # within the tie: the prior costs nothing
    assert gate.choose(candidates)["name"] == "prior"
    candidates[2]["albedo_l1"] = None  # unscored: never chosen
    assert gate.choose(candidates)["name"] == "prior"
    # between the two network-free candidates the better one ships, however close (the tie is for weights)
    candidates[0]["albedo_l1"] = 0.1 * (1 + gate.TIE_TOLERANCE / 2)
    assert gate.choose(candidates)["name"] == "prior"
    candidates[0]["albedo_l1"], candidates[1]["albedo_l1"] = 0.1, 0.1 * (1 + gate.TIE_TOLERANCE / 2)
    assert gate.choose(candidates)["name"] == "straight"
    assert gate.choose([{"name": "trained", "albedo_l1": 0.3}])["name"] == "trained"


def test_a_trained_b_whose_gain_a_few_val_frames_carry_does_not_ship():
    """The bench's occluded case: a trained B 4 % lower on the mean of 12 val frames, winning 8 of them by a little
    and losing the others by as much, against one lower on every frame. Only the second ships."""
    prior = [0.28] * 12
    uneven = [0.28 - 0.07, 0.28 - 0.05, 0.28 - 0.04, 0.28 - 0.03, 0.28 - 0.02, 0.28 - 0.02, 0.28 - 0.005,
              0.28 - 0.002, 0.28 + 0.006, 0.28 + 0.02, 0.28 + 0.03, 0.28 + 0.04]
    steady = [0.28 - 0.012 + 0.002 * (i % 3) for i in range(12)]
    for frames, ships in ((uneven, "prior"), (steady, "trained")):
        candidates = [{"name": "straight", "albedo_l1": 0.38, "albedo_l1_frames": [0.38] * 12},
                      {"name": "prior", "albedo_l1": 0.28, "albedo_l1_frames": prior},
                      {"name": "trained", "albedo_l1": float(np.mean(frames)), "albedo_l1_frames": frames}]
        assert candidates[2]["albedo_l1"] * (1 + gate.TIE_TOLERANCE) < 0.28  # the mean alone would ship it
        assert gate.choose(candidates)["name"] == ships, frames
    t = gate.paired_t(uneven, prior)
    assert -gate.SIGNIFICANCE < t < 0  # lower, within the spread
    # closed forms: a constant gain has no spread; too few frames, or frames that do not pair, leave the mean alone
    assert gate.paired_t([1.0, 1.0, 1.0], [2.0, 2.0, 2.0]) == -np.inf
    assert gate.paired_t([1.0, 3.0, 2.0], [2.0, 2.0, 2.0]) == pytest.approx(0.0)
    assert gate.paired_t([0.1, 0.2], [0.2, 0.3]) is None and gate.paired_t([0.1] * 3, [0.2] * 4) is None
    np.testing.assert_allclose(gate.paired_t([1.0, 2.0, 4.0], [0.0, 0.0, 0.0]), (7 / 3) / np.sqrt((7 / 3) / 3))


def test_the_run_ships_the_best_candidate_and_a_broken_gate_is_caught(synthetic_dataset, tmp_path, monkeypatch):
    run = tmp_path / "run"
    assert main(["train", str(synthetic_dataset), "--out", str(run), *TRAIN]) == 0
    record = json.loads((run / SHIPPED_NAME).read_text())
    assert [c["name"] for c in record["candidates"]] == ["straight", "prior", "trained"]
    for candidate in record["candidates"]:  # the recorded numbers are the checkpoints' own
        assert candidate["albedo_l1"] == pytest.approx(_val_albedo(run / candidate["checkpoint"], synthetic_dataset),
                                                       rel=1e-6)
    assert_never_worse(record, run, synthetic_dataset)
    # refraction ignored is far worse than the prior on these spheres, so it cannot ship
    by_name = {c["name"]: c for c in record["candidates"]}
    assert by_name["straight"]["albedo_l1"] > 5 * by_name["prior"]["albedo_l1"] and record["shipped"] != "straight"
    assert (run / "bake_error.png").read_bytes().startswith(b"\x89PNG")

    # a trained B made worse than the prior (a random head far from its base) is not shipped
    save_random_head(run, scale=0.5)
    record = gate.gate_run(synthetic_dataset, run, device="cpu")
    by_name = {c["name"]: c for c in record["candidates"]}
    assert by_name["trained"]["albedo_l1"] > 1.5 * by_name["prior"]["albedo_l1"]
    assert record["shipped"] == "prior" and shipped_checkpoint(run).parent.name == "prior"
    assert isinstance(load_generator(run), BaseOnlyGenerator)  # what score, onnx and the preview read
    assert_never_worse(record, run, synthetic_dataset)

    # the same check catches a gate that ships the worst candidate
    monkeypatch.setattr(gate, "choose", lambda found, tolerance=0: max(found, key=lambda c: c["albedo_l1"]))
    broken = gate.gate_run(synthetic_dataset, run, device="cpu")
    assert broken["shipped"] != "prior"  # the worst of them
    with pytest.raises(AssertionError):
        assert_never_worse(broken, run, synthetic_dataset)
    monkeypatch.undo()

    # training on without the gate forgets the old choice: the run stands for its latest checkpoint again
    assert main(["train", str(synthetic_dataset), "--out", str(run), *TRAIN[:2], "--steps", "13", "--device", "cpu",
                 "--batch-size", "2", "--resume", "--no-gate"]) == 0
    assert not (run / SHIPPED_NAME).exists()
    assert shipped_checkpoint(run) == list_checkpoints(run)[-1]
    assert read_checkpoint_config(run)["step"] == 13


def test_size_none_is_the_prior_alone_and_exports_as_such(synthetic_dataset, tmp_path):
    import onnx
    import onnxruntime

    run = tmp_path / "none"
    assert main(["train", str(synthetic_dataset), "--out", str(run), "--size", "none", "--device", "cpu"]) == 0
    (checkpoint,) = list_checkpoints(run)
    config = read_checkpoint_config(checkpoint)
    assert config["step"] == 0 and config["size"] == "none" and config["model"]["base"] == "analytic"
    model = load_generator(checkpoint)
    assert isinstance(model, BaseOnlyGenerator) and sum(p.numel() for p in model.parameters()) == 0
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert log[0]["split"] == "val" and log[0]["albedo_l1"] == pytest.approx(
        _val_albedo(checkpoint, synthetic_dataset), rel=1e-6)

    assert main(["onnx", str(run)]) == 0
    graph = onnx.load(run / "generator.onnx")
    assert len(graph.graph.initializer) == 0, "no weights: the file holds the prior's slice alone"
    frames = FramesWithPrior(RefractionFrames(synthetic_dataset, "val"))
    batch = frames.batch([0])
    session = onnxruntime.InferenceSession(str(run / "generator.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["opaque", "glass", "prior"]
    (output,) = session.run(None, {"opaque": batch["opaque"].numpy(), "glass": batch["glass"].numpy(),
                                   "prior": batch["prior"].numpy()})
    np.testing.assert_array_equal(output, batch["prior"][:, PRIOR_POSITION].numpy())


def test_a_method_without_a_network_free_stand_in_ships_its_trained_b(synthetic_dataset, tmp_path):
    run = tmp_path / "uv"
    assert main(["train", str(synthetic_dataset), "--out", str(run), "--method", "uv", *TRAIN]) == 0
    record = json.loads((run / SHIPPED_NAME).read_text())
    assert record["shipped"] == "trained" and [c["name"] for c in record["candidates"]] == ["trained"]
    assert "no network-free candidate" in record["reason"]
    assert (run / "bake_error.png").is_file()  # its error image reads the objects' textures


def test_without_val_frames_the_trained_b_ships_and_the_record_says_why(tmp_path):
    from synthetic_dataset import write_synthetic_dataset

    dataset = tmp_path / "eight"
    write_synthetic_dataset(dataset, frames=8, resolution=16)  # frames 0..7: no val frame (i % 10 == 8)
    run = tmp_path / "run"
    assert main(["train", str(dataset), "--out", str(run), "--size", "xs", "--steps", "2", "--device", "cpu",
                 "--batch-size", "2"]) == 0
    record = json.loads((run / SHIPPED_NAME).read_text())
    assert record["shipped"] == "trained" and "no val frames" in record["reason"]
    assert shipped_checkpoint(run) == list_checkpoints(run)[-1]
