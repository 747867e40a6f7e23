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
