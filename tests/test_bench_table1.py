"""bench table1's verdicts: the best learned method per column, ties within 2 std, SSNRB against a baseline."""

from ssnrb.bench.stats import mean_std
from ssnrb.bench.table1 import dataset_name, format_markdown, ssnrb_ahead, ties_and_best


def _rows(values: dict) -> dict:
    """method -> per-seed values of one lower-is-better column 'l1' (and 'ssim', higher is better, = -l1)."""
    return {method: {"metrics": {"l1": mean_std(seeds), "ssim": mean_std([-v for v in seeds])},
                     "timing_ms": {"ms_b": mean_std([1.0]), "ms_lookup": mean_std([]), "ms_r": mean_std([2.0])}}
            for method, seeds in values.items()}


def test_best_ties_and_verdicts_follow_two_std():
    rows = _rows({"ssnrb": [0.10, 0.11, 0.12], "glassnet": [0.115, 0.125, 0.135], "uv": [0.20, 0.21, 0.22],
                  "oracle": [0.01, 0.01, 0.01]})
    best, ties = ties_and_best(rows, "l1", "lower")
    assert best == "ssnrb" and ties == {"glassnet"}  # 0.015 apart, std 0.01: a tie; the oracle is no contender
    assert ties_and_best(rows, "ssim", "higher") == ("ssnrb", {"glassnet"})
    assert ssnrb_ahead(rows, "l1", "lower", "glassnet") == "tie"
    assert ssnrb_ahead(rows, "l1", "lower", "uv") == "ahead"
    assert ssnrb_ahead(rows, "ssim", "higher", "uv") == "ahead"
    behind = _rows({"ssnrb": [0.30, 0.30, 0.30], "uv": [0.20, 0.21, 0.22]})
    assert ssnrb_ahead(behind, "l1", "lower", "uv") == "behind"
    assert ssnrb_ahead(behind, "l1", "lower", "glassnet") == "n/a"


def test_the_table_marks_best_and_ties():
    rows = _rows({"ssnrb": [0.10, 0.11, 0.12], "glassnet": [0.115, 0.125, 0.135], "uv": [0.20, 0.21, 0.22]})
    for method in rows:  # the other columns: one value, no spread
        for name in ("lpips", "dists", "flip", "t_l1", "t_ssim", "t_amp", "r_l1", "r_albedo_l1"):
            rows[method]["metrics"][name] = mean_std([])
    result = {"seeds": 3, "size": "s", "steps": 10, "train_seconds": 1.0, "seconds": 2.0, "machine": {"cpus": 2},
              "scenes": {"bunny": {"frames": 12, "frames_with_glass": 12, "image_target": "x", "rows": rows}}}
    text = format_markdown(result)
    assert "| SSNRB | **0.1100 ± 0.0100** |" in text
    assert "| GlassNet | 0.1250 ± 0.0100 *(tie)* |" in text
    assert "SSNRB against CrystalNet-UV: ahead beyond 2 std on L1, SSIM" in text
    assert "SSNRB against GlassNet: ahead beyond 2 std on nothing; L1 tie, SSIM tie" in text
    assert "## bunny (draft, 64 px; 12 test frames" in text
    assert "## bunny (draft, 128 px; 12 test frames" in format_markdown({**result, "resolution": 128})


def test_another_resolution_gets_datasets_of_its_own():
    # bench base and pareto share the draft datasets; a 128-px table must not resume into them
    assert dataset_name("bunny", 64) == "bunny_draft"
    assert dataset_name("bunny", 128) == "bunny_draft_128"


def test_a_bench_child_yields_its_marked_lines_and_a_failed_one_names_itself(tmp_path, monkeypatch):
    import pytest

    from ssnrb.bench.workspace import child_lines, child_result

    (tmp_path / "bench_child_probe.py").write_text(
        "import sys\nprint('noise')\nprint('MARK {\"a\": 1}')\nprint('MARK {\"b\": 2}', flush=True)\n"
        "sys.exit(int(sys.argv[1]))\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    assert list(child_lines("bench_child_probe", [0], "MARK ", "probe")) == ['{"a": 1}', '{"b": 2}']
    assert child_result("bench_child_probe", [0], "MARK ", "probe") == {"a": 1}
    with pytest.raises(RuntimeError, match="probe failed \\(exit 3\\):\nnoise"):
        list(child_lines("bench_child_probe", [3], "MARK ", "probe"))
    with pytest.raises(RuntimeError, match="probe failed \\(exit 0\\)"):
        list(child_lines("bench_child_probe", [0], "NOTHING ", "probe"))
