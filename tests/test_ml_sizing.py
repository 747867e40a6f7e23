"""--size auto: the ladder is trained and measured, the smallest good rung becomes the run's model."""

import json

import pytest
import torch
import torch.nn as nn
from torch.utils.flop_counter import FlopCounterMode

from synthetic_dataset import synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.ml.models.checkpoint import list_checkpoints, load_generator
from ssnrb.formats.frames import GLASS_CHANNELS, OPAQUE_CHANNELS
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.ml.models.inference import predict_rbuffer
from ssnrb.ml.models.generator import GeneratorConfig, RBufferGenerator
from ssnrb.ml.train.sizing import LADDER_FILE, choose_rung, conv_flops, ms_per_frame

SETTINGS = dict(device="cpu", batch_size=2, lr=2e-3, log_every=1, val_every=10, checkpoint_every=10, progress=False)


def test_conv_flops_are_exact_for_one_conv_and_agree_with_torch_for_b():
    conv = nn.Conv2d(3, 5, 3, padding=1)
    x = torch.randn(1, 3, 6, 7)
    assert conv_flops(conv, x) == 6 * 7 * 5 * (2 * 3 * 9 + 1)
    model = RBufferGenerator(GeneratorConfig.for_size("ssnrb", "xs")).eval()
    opaque, glass = torch.randn(1, OPAQUE_CHANNELS, 16, 16), torch.rand(1, 2, GLASS_CHANNELS, 16, 16)
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        model(opaque, glass)
    ours = conv_flops(model, opaque, glass)
    # torch counts 2 per multiply-add and no bias adds: ours is a little higher, never lower
    assert counter.get_total_flops() <= ours <= 1.05 * counter.get_total_flops()
    assert ms_per_frame(model, opaque, glass, repeats=2, warmup=1) > 0


def test_the_smallest_rung_within_five_percent_of_the_best_is_chosen():
    rungs = [{"size": "xs", "parameters": 10, "val_r_l1": 0.106},
             {"size": "s", "parameters": 40, "val_r_l1": 0.104},
             {"size": "m", "parameters": 160, "val_r_l1": 0.100}]
    assert choose_rung(rungs)["size"] == "s"  # xs is 6 % worse than m, s 4 %
    assert choose_rung(rungs, tolerance=0.10)["size"] == "xs"
    assert choose_rung(rungs, tolerance=0.0)["size"] == "m"
    with pytest.raises(SsnrbError, match="validation R.L1"):
        choose_rung([{"size": "xs", "parameters": 1, "val_r_l1": None}])


def test_size_auto_trains_the_ladder_and_leaves_a_normal_run_folder(synthetic_dataset, tmp_path):
    from ssnrb.ml.train.sizing import train_auto

    out = tmp_path / "auto"
    summary = train_auto(synthetic_dataset, method="ssnrb", steps=10, out_dir=out, ladder=("xs", "s"), **SETTINGS)
    ladder = json.loads((out / LADDER_FILE).read_text())
    assert [r["size"] for r in ladder["rungs"]] == ["xs", "s"]
    for rung in ladder["rungs"]:
        assert rung["parameters"] > 0 and rung["flops"] > 0 and rung["ms_per_frame"] > 0
        assert rung["val_r_l1"] is not None and rung["steps"] == 10
    assert ladder["rungs"][0]["flops"] < ladder["rungs"][1]["flops"]
    chosen = [r for r in ladder["rungs"] if r["chosen"]]
    assert len(chosen) == 1 and chosen[0]["size"] == ladder["chosen"] == summary["size"]
    assert chosen[0]["size"] == choose_rung(ladder["rungs"])["size"]
    # the run folder's own checkpoint is the chosen rung's, usable as any run
    assert [p.name for p in list_checkpoints(out)] == ["step_0000010.json"]
    model = load_generator(out)
    assert model.config.size == ladder["chosen"]
    frames = RefractionFrames(synthetic_dataset, "test")
    assert predict_rbuffer(out, frames[0])["coordinates"].shape == (3, 32, 32)
    assert (out / "log.jsonl").is_file()
    with pytest.raises(SsnrbError, match="already holds checkpoints"):
        train_auto(synthetic_dataset, method="ssnrb", steps=10, out_dir=out, ladder=("xs", "s"), **SETTINGS)
    # resuming with the same budget re-chooses without training again
    again = train_auto(synthetic_dataset, method="ssnrb", steps=10, out_dir=out, resume=True, ladder=("xs", "s"),
                       **SETTINGS)
    assert again["size"] == summary["size"] and again["train_loss"] is None


def test_the_cli_trains_size_auto(synthetic_dataset, tmp_path, capsys):
    out = tmp_path / "cli_auto"
    code = main(["train", str(synthetic_dataset), "--size", "auto", "--steps", "2", "--out", str(out),
                 "--device", "cpu", "--batch-size", "2"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "size auto chose" in printed and "GFLOP" in printed
    rungs = {r["size"]: r for r in json.loads((out / LADDER_FILE).read_text())["rungs"]}
    assert list(rungs) == ["none", "xs", "s", "m"]
    # the first rung is B without a network: nothing trained, no weights, no convolutions
    assert rungs["none"]["parameters"] == 0 and rungs["none"]["flops"] == 0 and rungs["none"]["steps"] == 0
    assert rungs["none"]["val_r_l1"] is not None
    assert "ships " in printed and (out / "shipped.json").is_file()
