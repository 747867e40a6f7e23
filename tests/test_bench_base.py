"""bench base: a part of the table is named by its scenes and rows, and an unknown name is refused before any work."""

import pytest

from ssnrb.bench.analytic_base import run_bench
from ssnrb.errors import SsnrbError


def test_an_unknown_row_or_scene_is_refused_before_anything_is_built(tmp_path):
    with pytest.raises(SsnrbError, match="no row or scene ssnrb-bogus"):
        run_bench(tmp_path / "work", tmp_path / "out", rows=["ssnrb-bogus"])
    with pytest.raises(SsnrbError, match="no row or scene teapot"):
        run_bench(tmp_path / "work", tmp_path / "out", scenes=("teapot",))
    assert not (tmp_path / "work").exists() and not (tmp_path / "out").exists()
