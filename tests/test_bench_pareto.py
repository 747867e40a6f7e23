"""bench/pareto.py: the Pareto front, and a tiny scored run on the synthetic dataset (no Blender).

The tiny run trains each network a few steps at 16x16 (seconds), scores it against the
dataset's own beauty (there is no Cycles reference without Blender), and checks the
result's schema, the size ladder, the fronts and the chart file.
"""

import json
import math

import pytest

from synthetic_dataset import write_synthetic_dataset
from ssnrb.bench.pareto import assemble, format_table, mark_fronts, pareto_front, score
from ssnrb.bench.pareto_chart import draw
from ssnrb.formats import contract
from ssnrb.ml.train.train_generator import train
from ssnrb.ml.train.train_renderer import train_renderer

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SETTINGS = dict(device="cpu", batch_size=4, lr=3e-3, progress=False, val_every=100, checkpoint_every=100)


def test_the_front_keeps_exactly_the_undominated_points():
    points = [{"name": "fast_bad", "ms": 1.0, "err": 0.5},
              {"name": "slow_good", "ms": 100.0, "err": 0.1},
              {"name": "middle", "ms": 10.0, "err": 0.3},
              {"name": "dominated", "ms": 20.0, "err": 0.35},     # middle is faster and better
              {"name": "tie_in_ms", "ms": 10.0, "err": 0.31},     # same ms as middle, worse error
              {"name": "no_error", "ms": 0.1, "err": None}]       # unscored: never on the front
    assert pareto_front(points, "ms", "err") == ["fast_bad", "middle", "slow_good"]
    twins = [{"name": "a", "ms": 1.0, "err": 0.2}, {"name": "b", "ms": 1.0, "err": 0.2}]
    assert pareto_front(twins, "ms", "err") == ["a", "b"]  # equal in both: neither dominates


def test_mark_fronts_flags_each_point_for_both_errors():
    points = [{"name": "a", "total_ms": 1.0, "t_l1": 0.2, "flip": 0.1},
              {"name": "b", "total_ms": 2.0, "t_l1": 0.1, "flip": 0.3},
              {"name": "c", "total_ms": 3.0, "t_l1": 0.3, "flip": 0.05}]
    fronts = mark_fronts(points)
    assert fronts == {"t_l1": ["a", "b"], "flip": ["a", "c"]}
    assert [(p["on_front_t_l1"], p["on_front_flip"]) for p in points] == [(True, True), (True, False), (False, True)]
    # an unrealisable point (the oracle) is never on a front and dominates nothing
    points.append({"name": "oracle", "total_ms": 0.5, "t_l1": 0.01, "flip": 0.01, "realisable": False})
    assert mark_fronts(points) == fronts and not points[-1]["on_front_t_l1"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("pareto")
    dataset = root / "data"
    write_synthetic_dataset(dataset, frames=20, resolution=16, texture_scale=2)
    generators = {}
    for size in ("xs", "s"):
        train(dataset, method="ssnrb", size=size, steps=20, out_dir=root / f"ssnrb_{size}", **SETTINGS)
        generators[f"ssnrb/{size}"] = root / f"ssnrb_{size}"
    train(dataset, method="uv", size="xs", steps=20, out_dir=root / "peer", architecture="crystalnet", **SETTINGS)
    generators["crystalnet/xs"] = root / "peer"
    train_renderer(dataset, generator=root / "ssnrb_xs", rbuffer_source="truth", size="xs", steps=20,
                   out_dir=root / "r_truth", **SETTINGS)
    train_renderer(dataset, size="xs", steps=20, out_dir=root / "r_glassnet", **SETTINGS)
    test_frames = contract.frames_of_split(contract.read_manifest(dataset), "test")
    points = score(dataset, generators, root / "r_truth", root / "r_glassnet", test_frames, references=None,
                   timing_threads=(1,), repeats=3)
    baselines = {"methods": {"cycles_1spp": {"ms_per_frame": 50.0, "t_l1": 0.5, "flip": 0.6},
                             "cycles_4spp": {"ms_per_frame": 90.0, "t_l1": 0.2, "flip": 0.3}},
                 "gbuffer_ms_per_frame": 5.0, "frames": test_frames, "eevee_taa_samples": 4}
    result = assemble(points, baselines, {"timing_repeats": 3}, {"training": 1.0}, (1,), "threads_1")
    return root, result


def test_a_tiny_run_has_every_point_with_finite_numbers(tiny):
    _, result = tiny
    by_name = {p["name"]: p for p in result["points"]}
    assert set(by_name) == {"ssnrb/xs", "ssnrb/s", "crystalnet/xs", "glassnet", "identity", "oracle",
                            "cycles_1spp", "cycles_4spp"}
    for name in ("ssnrb/xs", "ssnrb/s", "crystalnet/xs", "glassnet", "identity", "oracle"):
        point = by_name[name]
        for key in ("t_l1", "flip", "l1", "ssim"):
            assert math.isfinite(point[key]) and 0.0 <= point[key] <= 1.0, (name, key, point[key])
        ms = point["ms"]["threads_1"]
        assert ms["r"] > 0 and ms["total"] >= ms["r"]
        assert point["total_ms"] == ms["total"]
        assert point["parameters"]["total"] == point["parameters"]["b"] + point["parameters"]["r"]
    for name in ("ssnrb/xs", "ssnrb/s", "crystalnet/xs"):  # B's stage and R-buffer metrics exist
        point = by_name[name]
        assert point["ms"]["threads_1"]["b"] > 0 and point["ms"]["threads_1"]["lookup"] > 0
        assert 0.0 <= point["r_l1"] < 1.0 and 0.0 <= point["val_r_l1"] < 1.0
        assert point["gflops"]["b"] > 0
    assert by_name["crystalnet/xs"]["architecture"] == "crystalnet" and by_name["crystalnet/xs"]["method"] == "uv"
    assert by_name["oracle"]["r_l1"] == pytest.approx(0.0, abs=1e-6)  # the oracle is R.L1's own reference
    assert by_name["glassnet"]["r_l1"] is None and by_name["glassnet"]["ms"]["threads_1"]["b"] is None
    # the larger B costs more
    assert by_name["ssnrb/s"]["parameters"]["b"] > 4 * by_name["ssnrb/xs"]["parameters"]["b"]
    assert by_name["ssnrb/s"]["gflops"]["b"] > by_name["ssnrb/xs"]["gflops"]["b"]


def test_the_ladder_fronts_and_files(tiny, tmp_path):
    root, result = tiny
    ladder = result["size_auto"]
    assert result["size_ladder"]["ssnrb"] is ladder
    assert [r["size"] for r in ladder["rungs"]] == ["xs", "s"]
    chosen = next(r for r in ladder["rungs"] if r["chosen"])
    best = min(r["val_r_l1"] for r in ladder["rungs"])
    assert chosen["size"] == ladder["chosen"] and chosen["val_r_l1"] <= 1.05 * best
    smaller_good = [r for r in ladder["rungs"] if r["val_r_l1"] <= 1.05 * best and r["parameters"] < chosen["parameters"]]
    assert not smaller_good
    assert "vs_paper_width" not in ladder  # no size m rung in the tiny run
    for key, front in result["fronts"].items():
        flagged = [p["name"] for p in result["points"] if p[f"on_front_{key}"]]
        assert sorted(flagged) == sorted(front) and front
        xs = [next(p["total_ms"] for p in result["points"] if p["name"] == n) for n in front]
        assert xs == sorted(xs)
    assert all("reference" in p for p in result["points"] if p.get("kind") != "render")  # scored vs the beauty
    json.dumps(result)  # JSON-ready
    table = format_table(result)
    assert "ssnrb/xs" in table and "size ladder ssnrb" in table
    draw(result, tmp_path / "pareto.png")
    assert (tmp_path / "pareto.png").stat().st_size > 10_000
