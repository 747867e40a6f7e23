"""bench/pareto.py: the Pareto front, and a tiny scored run on the test scene with its Cycles rows rendered.

The tiny run exports the test scene at 16x16, trains each network a few steps (seconds),
renders the Cycles rows and their high-spp reference with bench/render_baselines.py (EEVEE
left out: its shaders take longer to compile than the rest of the run), scores the networks
against that reference, and checks the result's schema, the size ladder, the fronts and the
chart file.
"""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from blender_scenes import export, write_scene
from ssnrb.bench.pareto import _load_references, assemble, format_table, mark_fronts, pareto_front, score
from ssnrb.bench.pareto_chart import draw
from ssnrb.bench.render_baselines import REFERENCE_SPP, run as render_baselines
from ssnrb.formats import contract
from ssnrb.formats.frames import read_gbuffer
from ssnrb.ml.image.display import display
from ssnrb.ml.eval.image_metrics import frame_metrics
from ssnrb.ml.train.train_generator import train
from ssnrb.ml.data.renderer_frames import load_beauty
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


CYCLES_LADDER = (1, 16)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("pareto")
    blend = write_scene(root / "scene.blend", orbit=True)
    dataset = root / "data"
    assert export(blend, dataset, frames=20, res=16) == 0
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
    baselines = render_baselines(str(blend), str(dataset), frames=len(test_frames), out=str(root / "baselines"),
                                 gbuffer_repeats=0, spp_ladder=CYCLES_LADDER, eevee=False, denoise=False)
    references = _load_references(root / "baselines", baselines)
    points = score(dataset, generators, root / "r_truth", root / "r_glassnet", test_frames, references=references,
                   timing_threads=(1,), repeats=3)
    result = assemble(points, baselines, {"timing_repeats": 3}, {"training": 1.0}, (1,), "threads_1")
    return root, dataset, baselines, references, result


def test_the_cycles_rows_are_rendered_against_their_own_reference(tiny):
    """More samples are closer to the high-spp reference, and the reference shows the dataset's own frames."""
    _, dataset, baselines, references, result = tiny
    by_name = {p["name"]: p for p in result["points"]}
    rows = [by_name[f"cycles_{spp}spp"] for spp in CYCLES_LADDER]
    assert [p["kind"] for p in rows] == ["render"] * len(CYCLES_LADDER) and "eevee_ssr" not in by_name
    for point in rows:
        assert point["total_ms"] > 0 and all(math.isfinite(point[key]) for key in ("t_l1", "flip", "l1", "ssim"))
    print("T.L1 " + ", ".join(f"{p['name']} {p['t_l1']:.4f}" for p in rows))
    assert rows[1]["t_l1"] < 0.6 * rows[0]["t_l1"]  # measured 0.33
    assert rows[1]["flip"] < rows[0]["flip"]
    assert baselines["reference_spp"] == REFERENCE_SPP and sorted(references) == baselines["frames"]
    assert baselines["cycles_denoising"] is False  # path tracing alone, as the exported beauty
    # the reference shows the dataset's own frames: the exported 2-spp beauty of each scored frame lies
    # between the 1- and 16-spp renders of it, and matches it once 4x4 blocks average the noise out
    manifest = contract.read_manifest(dataset)
    for index in baselines["frames"]:
        gbuffer = read_gbuffer(dataset, index, manifest)
        glass = np.maximum.reduce([gbuffer[f"glass{g['slot']}.coverage"] for g in manifest["glass"]]) > 0.5
        reference = torch.from_numpy(np.ascontiguousarray(references[index].transpose(2, 0, 1)))
        exported = torch.from_numpy(load_beauty(dataset, index)).double()
        values = frame_metrics(reference, exported, torch.from_numpy(glass[None]))
        blocks = float((F.avg_pool2d(display(exported)[None], 4) - F.avg_pool2d(display(reference)[None], 4)).abs()
                       .mean())
        print(f"frame {index}: exported beauty T.L1 {values['t_l1']:.4f}, 4x4-block L1 {blocks:.4f}")
        assert rows[1]["t_l1"] < values["t_l1"] < rows[0]["t_l1"]  # measured 0.045 < 0.09-0.10 < 0.137
        assert blocks < 0.04  # measured 0.025; the next frame's state rendered instead: 0.063


def test_a_tiny_run_has_every_point_with_finite_numbers(tiny):
    result = tiny[-1]
    by_name = {p["name"]: p for p in result["points"]}
    assert set(by_name) == {"ssnrb/xs", "ssnrb/s", "crystalnet/xs", "glassnet", "identity", "analytic", "oracle",
                            "cycles_1spp", "cycles_16spp"}
    for name in ("ssnrb/xs", "ssnrb/s", "crystalnet/xs", "glassnet", "identity", "analytic", "oracle"):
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
    assert by_name["analytic"]["r_l1"] < by_name["identity"]["r_l1"]  # the prior bends the view the right way
    assert by_name["glassnet"]["r_l1"] is None and by_name["glassnet"]["ms"]["threads_1"]["b"] is None
    # the larger B costs more
    assert by_name["ssnrb/s"]["parameters"]["b"] > 4 * by_name["ssnrb/xs"]["parameters"]["b"]
    assert by_name["ssnrb/s"]["gflops"]["b"] > by_name["ssnrb/xs"]["gflops"]["b"]


def test_the_ladder_fronts_and_files(tiny, tmp_path):
    result = tiny[-1]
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
    assert not any("reference" in p for p in result["points"])  # scored against the rendered reference, not the beauty
    json.dumps(result)  # JSON-ready
    table = format_table(result)
    assert "ssnrb/xs" in table and "size ladder ssnrb" in table
    draw(result, tmp_path / "pareto.png")
    assert (tmp_path / "pareto.png").stat().st_size > 10_000
