"""The R-buffer experiment: ssnrb, screen and uv with equal step budgets, plus references.

    python -m ssnrb.bench.rbuffer_experiment DATASET --steps N --out bench/results

Trains B for each method (same size, steps, batch, learning rate and seed) on DATASET's
'train' split, then scores every method and the non-neural references (``oracle``: the
ray-traced target through the same screen-space lookup; ``identity``: refraction ignored)
on the held-out 'test' split. Writes OUT/rbuffer_table.json and prints a table.

Two error columns, because they answer different questions:
- ``albedo_l1``: L1 against the ray-traced refracted albedo (``target.albedo``), the one
  reference shared by every method; the oracle's value is the floor of screen-space methods.
- ``r_l1``: the paper's R.L1, L1 against the R-buffer texture that the method's *own*
  lookup gives for the ground truth: the screen-space lookup at Proj(target) for ssnrb,
  screen, identity and oracle (so the oracle scores 0), the object texture at the target
  UV for uv. uv's R.L1 therefore has another reference than the others'.

Runs go to RUNS/<method> (default: a folder beside the dataset) and are resumed when they
exist, so a second call with the same budget only re-scores. Reproducing the issue-9 table:

    python -m ssnrb scene new --template bunny --out /tmp/r9/bunny.blend
    python -m ssnrb export /tmp/r9/bunny.blend --out /tmp/r9/data --preset draft --no-beauty
    python -m ssnrb.bench.rbuffer_experiment /tmp/r9/data --steps 1500 --seeds 0 1 --ablation \
        --threads 1 --out bench/results
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

PAPER_ORDER = ("ssnrb", "screen", "uv")
METHODS = ("ssnrb", "screen", "uv")
COLUMNS = ("r_l1", "albedo_l1", "offscreen_fraction", "coordinate_error", "ndc_error", "uv_error",
           "index_accuracy")


def _rounded(metrics: dict) -> dict:
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in metrics.items()}


# the first ssnrb (absolute world position, world L1 only), for the before/after row
ABLATION = {"ssnrb_v0": {"method": "ssnrb", "base": "none", "ndc_weight": 0.0}}


def _mean_row(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if k != "seed" and all(isinstance(r.get(k), (int, float)) for r in rows)]
    mean = {}
    for key in keys:
        values = [r[key] for r in rows]
        same_int = all(isinstance(v, int) for v in values) and len(set(values)) == 1
        mean[key] = values[0] if same_int else round(sum(values) / len(values), 5)
    if len(rows) > 1:
        mean["per_seed"] = rows
    return mean


def _train_seconds(run_dir: Path) -> float | None:
    """Training time from the run's own log (so a resumed, already finished run keeps it)."""
    from ..formats.run_folder import read_log

    entries = [e for e in read_log(run_dir) if e.get("split") == "train" and "seconds" in e]
    return entries[-1]["seconds"] if entries else None


def run(dataset: str, steps: int, out: str = "bench/results", runs: str | None = None, size: str = "s",
        methods=METHODS, batch_size: int = 4, lr: float = 2e-3, seeds=(0,), ablation: bool = False,
        device: str = "cpu", progress: bool = True) -> dict:
    import torch

    from ..formats import contract
    from ..ml.models.checkpoint import load_generator
    from ..ml.data.refraction_frames import RefractionFrames
    from ..ml.eval.rbuffer_metrics import evaluate_split
    from ..ml.train.sizing import measure_model
    from ..ml.train.train_generator import train

    dataset_dir = Path(dataset)
    manifest = contract.read_manifest(dataset_dir)
    runs_dir = Path(runs) if runs else dataset_dir.parent / f"{dataset_dir.name}_rbuffer_runs"
    test = RefractionFrames(dataset_dir, "test", manifest=manifest)
    variants = {m: {"method": m} for m in methods}
    if ablation:
        variants.update(ABLATION)
    table, trained = {}, {}
    for name, variant in variants.items():
        options = dict(variant)
        method = options.pop("method")
        rows = []
        for seed in (seeds[:1] if name in ABLATION else seeds):  # the ablation row: first seed only
            run_dir = runs_dir / f"{name}_seed{seed}"
            started = time.monotonic()
            summary = train(dataset_dir, method=method, size=size, steps=steps, out_dir=run_dir, resume=True,
                            device=device, seed=seed, batch_size=batch_size, lr=lr, val_every=max(1, steps // 4),
                            progress=progress, **options)
            model = load_generator(run_dir, map_location=device)
            scored = evaluate_split(model, test, device=device)
            speed = measure_model(model.cpu(), test[0])  # B alone, batch 1, warm, on the CPU
            rows.append({"seed": seed, **_rounded(scored), "parameters": speed["parameters"],
                         "gflops": round(speed["flops"] / 1e9, 3), "ms_per_frame": speed["ms_per_frame"],
                         "steps": summary["step"],
                         "train_seconds": _train_seconds(run_dir),
                         "wall_seconds": round(time.monotonic() - started, 1)})
            trained[f"{name}_seed{seed}"] = str(run_dir)
        table[name] = {"method": method, **{k: v for k, v in options.items()}, **_mean_row(rows)}
    for reference in ("identity", "oracle"):
        table[reference] = _rounded(evaluate_split(reference, test))

    def order(metric):
        ranked = [m for m in PAPER_ORDER if m in table and table[m].get(metric) is not None]
        return sorted(ranked, key=lambda m: table[m][metric])

    result = {
        "what": "R-buffer generator B: ssnrb vs screen vs uv (equal step budgets) and references, held-out test split",
        "dataset": {"path": str(dataset_dir), "scene": manifest["scene"].get("name"),
                    "content_hash": manifest["scene"].get("content_hash"),
                    "resolution": manifest["settings"]["resolution"],
                    "texture_scale": manifest["settings"]["texture_scale"],
                    "glass_objects": len(manifest["glass"]), "opaque_objects": len(manifest["opaque_objects"]),
                    "frames": {split: len(contract.frames_of_split(manifest, split)) for split in ("train", "val", "test")}},
        "settings": {"size": size, "steps": steps, "batch_size": batch_size, "lr": lr, "seeds": list(seeds),
                     "device": device, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                     "machine": platform.machine(), "python": platform.python_version()},
        "runs": trained,
        "table": table,
        "order_by_albedo_l1": order("albedo_l1"),
        "order_by_r_l1": order("r_l1"),
        "paper_order": list(PAPER_ORDER),
        "notes": ["metrics of trained methods are means over the seeds (per_seed lists each)",
                  "albedo_l1: L1 against the ray-traced refracted albedo, shared by every method",
                  "r_l1: the paper's R.L1 against each method's own ground-truth lookup; uv's reference is the "
                  "object texture at the target UV, the others' the screen texture at Proj(target)",
                  "ssnrb_v0 (with --ablation): the first ssnrb, absolute world position and world L1 only; first seed only",
                  "ms_per_frame: B alone, batch 1, warm, CPU, this process"],
    }
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out_dir / "rbuffer_table.json", result)
    return result


def format_table(result: dict) -> str:
    rows = ["| method | R.L1 | L1 vs ray-traced albedo | off-screen | params | ms/frame | train s |",
            "|---|---|---|---|---|---|---|"]
    for name, row in result["table"].items():
        def cell(key, fmt="{:.4f}"):
            value = row.get(key)
            return fmt.format(value) if value is not None else "-"
        rows.append(f"| {name} | {cell('r_l1')} | {cell('albedo_l1')} | {cell('offscreen_fraction', '{:.3f}')} | "
                    f"{cell('parameters', '{:,}')} | {cell('ms_per_frame', '{:.1f}')} | {cell('train_seconds', '{:.0f}')} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ssnrb.bench.rbuffer_experiment", description=__doc__.split("\n")[0])
    parser.add_argument("dataset")
    parser.add_argument("--steps", type=int, required=True, help="training steps per method (equal budgets)")
    parser.add_argument("--out", default="bench/results", help="folder of rbuffer_table.json")
    parser.add_argument("--runs", help="folder of the trained runs (default: beside the dataset)")
    parser.add_argument("--size", default="s")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="train each method once per seed")
    parser.add_argument("--ablation", action="store_true", help="also train the first ssnrb (ssnrb_v0)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (1 is fastest on a busy 2-core machine)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from ..errors import SsnrbError

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        result = run(args.dataset, args.steps, args.out, args.runs, args.size, tuple(args.methods), args.batch_size,
                     args.lr, tuple(args.seeds), args.ablation, args.device, progress=not args.no_progress)
    except SsnrbError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(format_table(result))
    print(f"order by L1 vs ray-traced albedo: {' < '.join(result['order_by_albedo_l1'])} "
          f"(paper: {' < '.join(result['paper_order'])})")
    print(f"table: {Path(args.out) / 'rbuffer_table.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
