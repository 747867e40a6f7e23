"""bench preview-quality's scoring and table, on small arrays (the bench itself renders in Blender)."""

import numpy as np
import pytest

from ssnrb.bench import preview_quality


def test_glass_scores_read_only_the_glass_and_its_bounding_box():
    rng = np.random.default_rng(1)
    reference = rng.random((12, 16, 3)).astype(np.float32)
    glass = np.zeros((12, 16), bool)
    glass[3:7, 5:11] = True
    image = reference.copy()
    image[~glass] += 0.5  # wrong only outside the glass
    scores = preview_quality.score(reference, image, glass)
    assert scores["glass_l1"] == pytest.approx(0.0, abs=1e-7)
    assert scores["glass_flip"] == pytest.approx(0.0, abs=1e-6)
    assert scores["flip"] > 0.01
    shown = preview_quality._display(reference)
    wrong = reference.copy()
    wrong[glass] *= 0.5
    expected = np.abs(preview_quality._display(wrong) - shown)[glass].mean()
    assert preview_quality.score(reference, wrong, glass)["glass_l1"] == pytest.approx(expected, rel=1e-6)


def test_the_table_marks_the_row_the_button_shows():
    cell = {"mean": 0.1, "std": 0.01, "n": 2}
    rows = {name: {"glass_l1": cell, "glass_flip": cell, "flip": cell, "seconds": cell}
            for name in ("eevee_best", "analytic_shaded")}
    rows["eevee_equal_time"] = {**rows["eevee_best"], "samples": {"mean": 7.0, "std": 0.0, "n": 2}}
    table = preview_quality.format_markdown({"res": 256, "samples": 16, "reference_spp": 1024,
                                             "scenes": {"bunny": {"default": "analytic_shaded", "rows": rows}}})
    assert "| bunny | analytic_shaded (**shown**) | 0.1000 ± 0.0100 |" in table
    assert "eevee_equal_time (TAA 7)" in table


def test_the_trained_row_is_the_mean_over_seeds_of_each_seeds_mean_over_frames():
    """Two frames, three seeds: each seed's frames averaged first, then mean ± std over the seeds (not over the six
    (seed, frame) pairs, whose spread would count the frames' differences as the seeds')."""
    def row(value):
        return {"glass_l1": value, "glass_flip": value, "flip": value, "seconds": 1.0}

    per_frame = [{"rows": {"analytic_shaded_lit": row(0.5), "ssnrb_shaded_seed0": row(0.1),
                           "ssnrb_shaded_seed1": row(0.2), "ssnrb_shaded_seed2": row(0.3)}},
                 {"rows": {"analytic_shaded_lit": row(0.7), "ssnrb_shaded_seed0": row(0.3),
                           "ssnrb_shaded_seed1": row(0.4), "ssnrb_shaded_seed2": row(0.5)}}]
    trained, per_seed = preview_quality._seed_rows(per_frame)
    assert [s["glass_l1"] for s in per_seed] == pytest.approx([0.2, 0.3, 0.4])
    assert trained["glass_l1"]["mean"] == pytest.approx(0.3) and trained["glass_l1"]["n"] == 3
    assert trained["glass_l1"]["std"] == pytest.approx(0.1)  # over the three seeds' means
    assert all(set(e["rows"]) == {"analytic_shaded_lit"} for e in per_frame)


def test_a_trained_row_measured_alone_joins_the_earlier_results():
    cell = {"mean": 0.1, "std": 0.0, "n": 2}
    old = {metric: cell for metric in ("glass_l1", "glass_flip", "flip", "seconds")}
    earlier = {"res": 256, "machine": {"old": 1}, "scenes": {
        "bunny": {"default": "analytic_shaded_lit", "figure": "f.png",
                  "rows": {"eevee_best": old, "analytic_shaded_lit": old}}}}
    new = {metric: {"mean": 0.05, "std": 0.01, "n": 3} for metric in old}
    measured = {"machine": {"new": 1}, "scenes": {
        "bunny": {"default": "ssnrb_shaded", "figure": "f.png", "seeds": [{"shipped": "prior"}],
                  "rows": {"ssnrb_shaded": new, "analytic_shaded_lit": old}},
        "gem": {"default": "ssnrb_shaded", "rows": {"ssnrb_shaded": new}}}}
    merged = preview_quality.merge_rows(earlier, measured)
    bunny = merged["scenes"]["bunny"]
    assert set(bunny["rows"]) == {"eevee_best", "analytic_shaded_lit", "ssnrb_shaded"}
    assert bunny["default"] == "ssnrb_shaded" and bunny["seeds"] == [{"shipped": "prior"}]
    assert merged["scenes"]["gem"]["rows"]["ssnrb_shaded"] == new
    assert earlier["scenes"]["bunny"]["default"] == "analytic_shaded_lit"
    # the first run's machine stays; the rows measured again say where (their seconds are that machine's)
    assert merged["machine"] == {"old": 1}
    assert merged["remeasured"] == [{"scenes": ["bunny", "gem"], "rows": ["analytic_shaded_lit", "ssnrb_shaded"],
                                     "machine": {"new": 1}}]
    table = preview_quality.format_markdown({**merged, "samples": 16, "reference_spp": 1024})
    assert "ssnrb_shaded (**shown**) (1 seeds; ships prior x1)" in table
    assert "Measured again later: analytic_shaded_lit, ssnrb_shaded of bunny, gem" in table
    again = preview_quality.merge_rows(merged, measured)
    assert len(again["remeasured"]) == 2 and again["machine"] == {"old": 1}


def test_the_renderer_row_is_aggregated_apart_from_the_shaded_row():
    """ssnrb_shaded_seedK and ssnrb_r_seedK in the same frames: each prefix gathers only its own seeds, and once
    both are taken out the frames keep only the untrained rows."""
    def row(value):
        return {"glass_l1": value, "glass_flip": value, "flip": value, "seconds": 1.0}

    per_frame = [{"rows": {"analytic_shaded_lit": row(0.5), "ssnrb_shaded_seed0": row(0.1), "ssnrb_r_seed0": row(0.6),
                           "ssnrb_shaded_seed1": row(0.3), "ssnrb_r_seed1": row(0.8)}},
                 {"rows": {"analytic_shaded_lit": row(0.7), "ssnrb_shaded_seed0": row(0.3), "ssnrb_r_seed0": row(1.0),
                           "ssnrb_shaded_seed1": row(0.5), "ssnrb_r_seed1": row(1.2)}}]
    shaded, _ = preview_quality._seed_rows(per_frame)
    with_r, r_seeds = preview_quality._seed_rows(per_frame, preview_quality.RENDERER_SEED_ROW)
    assert shaded["glass_l1"]["mean"] == pytest.approx(0.3) and with_r["glass_l1"]["mean"] == pytest.approx(0.9)
    assert [s["glass_l1"] for s in r_seeds] == pytest.approx([0.8, 1.0])
    assert all(set(e["rows"]) == {"analytic_shaded_lit"} for e in per_frame)


def test_rows_measured_alone_are_only_the_trained_ones():
    import argparse

    from ssnrb.errors import SsnrbError

    with pytest.raises(SsnrbError, match="ssnrb_shaded and ssnrb_r"):
        preview_quality.run(argparse.Namespace(scenes=None, res=None, frames=None, rows=["eevee_best"], out="x",
                                               samples=None, seeds=None, work=None))
