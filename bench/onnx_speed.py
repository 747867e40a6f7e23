"""Milliseconds per frame of B run by ONNX Runtime against the same B in torch.

    python -m ssnrb.bench.onnx_speed [--out bench/results]   -> onnx_speed.json, onnx_speed.md

B: method ssnrb, size s, one glass layer, batch 1, float32, CPU, one thread in both
(torch.set_num_threads(1); onnxruntime intra- and inter-op threads 1). Each cell: warm-up
runs, then the median of 7 timed runs, torch and onnxruntime alternating. Speed does not depend on the weights, so the
network is freshly initialised (seed 0) and exported with ml/deploy/onnx.py's exporter.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

RESOLUTIONS = (64, 128, 256)
REPEATS = 7
WARMUP = 2


def _median_ms(*calls) -> list[float]:
    """Median ms of each call; the calls alternate run by run, so a busy moment of a shared machine
    slows all of them rather than one (ml/eval/timing)."""
    from ..ml.eval.timing import alternating_median_ms

    return alternating_median_ms(calls, REPEATS, warmup=WARMUP)


def run(out_dir: str = "bench/results", machine_note: str = "") -> dict:
    import numpy as np
    import onnxruntime
    import torch

    from ..ml.models.checkpoint import save_checkpoint
    from ..formats.frames import GLASS_CHANNELS, OPAQUE_CHANNELS
    from ..ml.models.generator import GeneratorConfig
    from ..ml.models.build import build_generator
    from ..ml.models.blocks import parameter_count
    from ..ml.deploy.onnx import export_onnx
    from ..formats import contract

    torch.set_num_threads(1)
    torch.manual_seed(0)
    config = GeneratorConfig.for_size("ssnrb", "s", num_objects=1, bounds={"min": [-1, -1, -1], "max": [1, 1, 1]})
    model = build_generator(config).eval()
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                           "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
                           "note": machine_note},
               "network": {"method": "ssnrb", "size": "s", "parameters": parameter_count(model), "glass_layers": 1,
                           "batch": 1, "threads": 1, "repeats": REPEATS, "warmup": WARMUP},
               "ms_per_frame": {}}
    with tempfile.TemporaryDirectory() as tmp:
        save_checkpoint(tmp, model, None, 0, {"dataset": {"schema_version": contract.SCHEMA_VERSION,
                                                          "content_hash": "benchmark", "bounds": config.bounds}})
        path = export_onnx(tmp, Path(tmp) / "b.onnx")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = 1, 1
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        for resolution in RESOLUTIONS:
            generator = np.random.default_rng(resolution)
            opaque = generator.standard_normal((1, OPAQUE_CHANNELS, resolution, resolution), dtype=np.float32)
            glass = generator.standard_normal((1, 1, GLASS_CHANNELS, resolution, resolution), dtype=np.float32)
            opaque_t, glass_t = torch.from_numpy(opaque), torch.from_numpy(glass)

            def torch_call():
                with torch.no_grad():
                    return model(opaque_t, glass_t)

            def onnx_call():
                return session.run(["output"], {"opaque": opaque, "glass": glass})[0]

            difference = float(np.abs(onnx_call() - torch_call().numpy()).max())
            torch_ms, onnx_ms = _median_ms(torch_call, onnx_call)
            results["ms_per_frame"][str(resolution)] = {"torch": round(torch_ms, 2), "onnxruntime": round(onnx_ms, 2),
                                                        "torch_over_onnx": round(torch_ms / onnx_ms, 2),
                                                        "max_abs_difference": difference}
            print(f"{resolution}^2: torch {torch_ms:.2f} ms, onnxruntime {onnx_ms:.2f} ms "
                  f"(x{torch_ms / onnx_ms:.2f}), max |diff| {difference:.2e}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "onnx_speed.json").write_text(json.dumps(results, indent=1) + "\n")
    lines = ["# B (ssnrb, size s) per frame: torch vs ONNX Runtime", "",
             f"One thread each, batch 1, one glass layer, median of {REPEATS} warm runs; "
             f"torch {results['machine']['torch']}, onnxruntime {results['machine']['onnxruntime']}. "
             + (machine_note or ""), "",
             "| resolution | torch ms | onnxruntime ms | torch / onnxruntime | max abs difference |", "|---|---|---|---|---|"]
    for resolution, cell in results["ms_per_frame"].items():
        lines.append(f"| {resolution}² | {cell['torch']:.2f} | {cell['onnxruntime']:.2f} | {cell['torch_over_onnx']:.2f} "
                     f"| {cell['max_abs_difference']:.1e} |")
    (out / "onnx_speed.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'onnx_speed.json'}, {out / 'onnx_speed.md'}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--note", default="", help="what else ran on the machine meanwhile")
    arguments = parser.parse_args()
    run(arguments.out, arguments.note)
