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
