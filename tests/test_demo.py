"""README's first command, in its small variant: scene, export, B x3, R x4, evaluation report."""

import json
import subprocess
import sys


def test_demo_tiny_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "ssnrb", "demo", "--tiny", "--out", str(out)], capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "SSNRB demo summary" in proc.stdout
    for name in ("table.md", "table.csv", "report.json", "figure.png"):
        assert (out / "report" / name).is_file(), name
    report = json.loads((out / "report" / "report.json").read_text())
    text = json.dumps(report)
    assert "NaN" not in text and "Infinity" not in text
    for method in ("SSNRB", "Screen (NDC)", "CrystalNet-UV", "GlassNet"):
        assert method in (out / "report" / "table.md").read_text()
    # The references against the ray-traced refracted albedo of the exported bunny: the lookup at the
    # traced target beats the lookup at the glass pixel itself. (The tiny budgets, B 60 and R 40 steps,
    # are too short to order the trained rows: there ssnrb's R.L1 and the oracle row's T.L1 are no
    # better than identity's; tests/test_evaluate.py orders them on a longer budget.)
    rows = {row["method"]: row["metrics"] for row in report["rows"] if row["method"] in ("oracle", "identity")}
    print(f"R.albedo oracle {rows['oracle']['r_albedo_l1']:.4f}, identity {rows['identity']['r_albedo_l1']:.4f}")
    assert rows["oracle"]["r_albedo_l1"] < 0.75 * rows["identity"]["r_albedo_l1"]  # measured 0.55
