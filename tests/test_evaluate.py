"""End to end on a tiny synthetic dataset: B (ssnrb, screen, uv, hybrid) and R (each + glassnet), then the report.

Measured (2 contended CPU cores, 1 torch thread): the seven 200-step trainings at 16x16
take ~10-15 s, the evaluation ~3 s.
"""

import csv
import json
import math

import pytest
import torch

from synthetic_dataset import write_synthetic_dataset
from ssnrb.cli import main
from ssnrb.errors import SsnrbError
from ssnrb.ml.eval.evaluate import evaluate
from ssnrb.ml.train.train_generator import train
from ssnrb.ml.train.train_renderer import train_renderer

SETTINGS = dict(size="xs", device="cpu", batch_size=4, lr=3e-3, progress=False, val_every=200, checkpoint_every=200)
METHODS = ("ssnrb", "screen", "uv", "hybrid")
IMAGE_METRICS = ("l1", "ssim", "flip", "t_l1", "t_ssim", "t_amp")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    dataset = root / "dataset"
    write_synthetic_dataset(dataset, frames=20, resolution=16, texture_scale=2)
    renderers = []
    for method in METHODS:
        train(dataset, method=method, steps=200, out_dir=root / f"b_{method}", **SETTINGS)
        # R as train-renderer trains it by default: with the direct-light input
        train_renderer(dataset, generator=root / f"b_{method}", rbuffer_source="predicted", steps=200,
                       out_dir=root / f"r_{method}", **SETTINGS)
        renderers.append(root / f"r_{method}")
    train_renderer(dataset, steps=200, out_dir=root / "r_glassnet", **SETTINGS)
    renderers.append(root / "r_glassnet")
    return root, dataset, renderers


@pytest.fixture(scope="module")
def report(runs):
    root, dataset, renderers = runs
    return evaluate([str(r) for r in renderers] + [str(root / "b_ssnrb")], dataset, root / "report",
                    timing_repeats=3, progress=False)


def test_every_method_gets_finite_numbers_and_the_references_are_there(report):
    rows = {row["label"]: row for row in report["rows"]}
    methods = [row["method"] for row in report["rows"]]
    assert sorted(methods) == sorted(["ssnrb", "screen", "uv", "hybrid", "glassnet", "ssnrb", "oracle", "identity",
                                      "analytic"])
    assert report["split"] == "test" and report["frames"] == 2
    for row in report["rows"]:
        if row["method"] in ("ssnrb", "screen", "uv", "hybrid", "glassnet", "oracle", "identity",
                             "analytic") and row["notes"][:1] != [
                "B run only: no renderer, so only R-buffer metrics"]:
            for name in IMAGE_METRICS:
                value = row["metrics"][name]
                assert value is not None and math.isfinite(value), (row["label"], name)
            assert row["timing_ms"]["ms_r"] > 0
        if row["method"] != "glassnet":
            assert math.isfinite(row["metrics"]["r_l1"]), row["label"]
        else:
            assert row["metrics"]["r_l1"] is None and "glassnet" in row["why_missing"]["r_l1"]
        for name in ("lpips", "dists"):
            if row["metrics"][name] is None:
                assert row["why_missing"][name].startswith("n/a") and "looked for" in row["why_missing"][name]
    oracle = next(r for r in report["rows"] if r["method"] == "oracle")
    identity = next(r for r in report["rows"] if r["method"] == "identity")
    assert oracle["metrics"]["r_l1"] == pytest.approx(0.0, abs=1e-6)
    assert identity["metrics"]["r_l1"] > 0.01
    analytic = next(r for r in report["rows"] if r["method"] == "analytic")
    assert analytic["metrics"]["r_l1"] < 0.5 * identity["metrics"]["r_l1"]  # the prior refracts (spheres, 16x16)
    assert analytic["timing_ms"]["ms_b"] > 0 and analytic["timing_ms"]["ms_lookup"] > 0
    b_only = next(r for r in report["rows"] if r["run"] == "b_ssnrb")
    assert b_only["metrics"]["l1"] is None and b_only["timing_ms"]["ms_b"] > 0 and b_only["timing_ms"]["ms_r"] is None
    ssnrb = next(r for r in report["rows"] if r["run"] == "r_ssnrb")
    assert ssnrb["metrics"]["r_l1"] == pytest.approx(b_only["metrics"]["r_l1"])  # R is fed B's own prediction
    assert all(ssnrb["timing_ms"][k] > 0 for k in ("ms_b", "ms_lookup", "ms_r"))
    assert len(rows) == len(report["rows"])


def test_the_rows_order_the_methods(report):
    """Through the same R the oracle R-buffer beats the identity one on T.L1; a trained ssnrb B beats identity on R.L1
    by more than its weight-free analytic prior does.

    The bounds come from this fixture (default R, direct light on) trained at seeds 0-4 (``seed=`` on both
    train and train_renderer; the fixture runs seed 0), and from broken variants planted in evaluate's
    rbuffer_result. T.L1 oracle / identity: 0.960, 0.874, 0.942, 0.791, 0.922 (mean 0.898, sd 0.068): with
    the direct-light input R leans little on its R-buffer at this budget, mean + 2 sd passes 1, so the bound
    can only catch an oracle row no better than identity (the oracle row fed the identity R-buffer: 1.000;
    fed the oracle R-buffer mirrored left-right: 2.67), not a slightly wrong oracle. R.L1 ssnrb / identity:
    0.392, 0.394, 0.417, 0.408, 0.386 (mean 0.400, sd 0.013, mean + 3 sd 0.439); B's rows replaced by its
    weight-free base, the analytic prior (a B that learned nothing): 0.464.
    """
    oracle = next(r for r in report["rows"] if r["method"] == "oracle")
    identity = next(r for r in report["rows"] if r["method"] == "identity")
    ssnrb = next(r for r in report["rows"] if r["run"] == "b_ssnrb")
    assert oracle["run"] == identity["run"] == "R of r_ssnrb"  # one renderer for both references
    print(f"T.L1 oracle {oracle['metrics']['t_l1']:.4f}, identity {identity['metrics']['t_l1']:.4f}; "
          f"R.L1 ssnrb {ssnrb['metrics']['r_l1']:.4f}, identity {identity['metrics']['r_l1']:.4f}")
    # worst of 5 seeds 0.960 (the fixture's seed 0); oracle row = identity's: 1.000 (see the docstring)
    assert oracle["metrics"]["t_l1"] < 0.99 * identity["metrics"]["t_l1"]
    # seeds 0.386-0.417, mean + 3 sd 0.439; B no better than its analytic prior: 0.464 (see the docstring)
    assert ssnrb["metrics"]["r_l1"] < 0.44 * identity["metrics"]["r_l1"]


def test_the_report_files_agree(report, runs):
    root = runs[0] / "report"
    on_disk = json.loads((root / "report.json").read_text())
    assert on_disk["rows"] == json.loads(json.dumps(report["rows"]))
    with open(root / "table.csv", newline="") as handle:
        lines = list(csv.DictReader(handle))
    ssnrb_l1 = next(l for l in lines if l["run"] == "r_ssnrb" and l["metric"] == "l1")
    assert float(ssnrb_l1["value"]) == pytest.approx(next(r for r in report["rows"] if r["run"] == "r_ssnrb")
                                                     ["metrics"]["l1"])
    table = (root / "table.md").read_text()
    for label in ("GlassNet", "CrystalNet-UV", "Screen (NDC)", "oracle R-buffer", "identity R-buffer", "T.Amp"):
        assert label in table
    assert "LPIPS n/a" in table or "lpips" not in json.dumps(report["perceptual"])
    figure = (root / "figure.png").read_bytes()
    assert figure[:8] == b"\x89PNG\r\n\x1a\n" and len(figure) > 10_000


def test_the_cli_verb_and_bad_runs(runs, tmp_path, capsys):
    root, dataset, renderers = runs
    assert main(["evaluate", str(renderers[-1]), "--data", str(dataset), "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "| GlassNet |" in out and (tmp_path / "rep" / "figure.png").is_file()
    with pytest.raises(SsnrbError, match="no checkpoint"):
        evaluate([str(tmp_path)], dataset, tmp_path / "x", progress=False)


def test_an_empty_test_split_falls_back_to_val_and_says_so(runs, tmp_path):
    _, _, renderers = runs
    small = tmp_path / "nine_frames"  # frames 0-8: frame 8 is val, none is test
    write_synthetic_dataset(small, frames=9, resolution=16, texture_scale=2, base_seed=3)
    report = evaluate([str(renderers[-1])], small, tmp_path / "rep", timing_repeats=1, progress=False)
    assert report["split"] == "val" and "test split is empty" in report["split_note"]
    assert "test split is empty" in (tmp_path / "rep" / "table.md").read_text()
    assert any("another dataset" in note for note in report["rows"][0]["notes"])


def test_run_folders_moved_together_still_find_their_b(runs, tmp_path):
    import shutil

    root, dataset, _ = runs
    moved = tmp_path / "moved"
    for name in ("b_ssnrb", "r_ssnrb"):
        shutil.copytree(root / name, moved / name)
    hidden = root / "b_ssnrb.hidden"
    (root / "b_ssnrb").rename(hidden)
    try:
        report = evaluate([str(moved / "r_ssnrb")], dataset, tmp_path / "rep", timing_repeats=1, progress=False)
        shutil.rmtree(moved / "b_ssnrb")
        with pytest.raises(SsnrbError, match="is gone"):
            evaluate([str(moved / "r_ssnrb")], dataset, tmp_path / "rep2", progress=False)
    finally:
        hidden.rename(root / "b_ssnrb")
    assert math.isfinite(report["rows"][0]["metrics"]["r_l1"])


def test_images_are_scored_against_the_test_frames_reference_when_they_have_one(runs, tmp_path):
    """With a reference.exr in every test frame (export --reference-spp), evaluate scores R's images against it:
    a copy of the beauty scores exactly as the beauty does, a doubled one scores differently; the report says so."""
    import shutil

    from ssnrb.formats import contract, dataset_folder
    from ssnrb.ml.data.renderer_frames import load_beauty

    root, dataset, renderers = runs
    copy = tmp_path / "dataset"
    shutil.copytree(dataset, copy)
    plain = evaluate([str(renderers[-1])], copy, tmp_path / "plain", timing_repeats=1, progress=False)
    assert "no reference" in plain["image_target"]
    test_frames = contract.frames_of_split(contract.read_manifest(copy), "test")
    scores = {}
    for scale in (1.0, 2.0):
        for index in test_frames:
            beauty = load_beauty(copy, index)
            dataset_folder.write_reference(copy, index, {f"reference.{c}": scale * beauty[i]
                                                         for i, c in enumerate(contract.RGB)},
                                           {"spp": 1024, "denoise": False})
        scores[scale] = evaluate([str(renderers[-1])], copy, tmp_path / f"ref{scale}", timing_repeats=1,
                                 progress=False)
    glassnet = lambda report: next(r for r in report["rows"] if r["method"] == "glassnet")["metrics"]  # noqa: E731
    assert "1024 spp" in scores[1.0]["image_target"]
    assert "1024 spp" in (tmp_path / "ref1.0" / "table.md").read_text()
    for name in ("l1", "flip", "t_l1"):
        assert glassnet(scores[1.0])[name] == pytest.approx(glassnet(plain)[name], abs=1e-12)
        assert abs(glassnet(scores[2.0])[name] - glassnet(plain)[name]) > 1e-3
