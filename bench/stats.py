"""What the benchmarks share for numbers: a warm median of a call's time, and mean ± std over seeds as a table cell."""

from __future__ import annotations

import statistics

from ..ml.eval import timing

REPEATS, WARMUP = 7, 2
# a call whose warm run takes longer than this is timed over SLOW_REPEATS runs (bf16 autocast on a CPU
# without AMX or AVX-512 BF16 takes seconds per frame)
SLOW_CALL_S, SLOW_REPEATS = 0.5, 2


def median_ms(call, repeats: int = REPEATS, warmup: int = WARMUP) -> float:
    """ml/eval/timing.median_ms with the benches' defaults and their shortcut for calls slower than SLOW_CALL_S."""
    return timing.median_ms(call, repeats, warmup, slow_call_s=SLOW_CALL_S, slow_repeats=SLOW_REPEATS)


def mean_std(values) -> dict:
    """{mean, std, n} of the values that are not None (std 0 for one value; None for none)."""
    values = [v for v in values if v is not None]
    if not values:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "n": len(values)}


def cell(stat) -> str:
    """A mean_std dict (or a plain number) as a table cell: 'mean ± std' over several seeds, 'n/a' for none."""
    if not isinstance(stat, dict):
        return "n/a" if stat is None else f"{stat:.4f}"
    if stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean']:.4f}" + (f" ± {stat['std']:.4f}" if stat.get("n", 0) > 1 else "")


def machine_facts(**extra) -> dict:
    """Where a benchmark ran: cores, platform, torch, the load average at the end (other work skews timings)."""
    import os
    import platform

    import torch

    return {"cpus": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None, **extra}


def folder_bytes(folder) -> int:
    """The bytes of every file under ``folder`` (a dataset, its array cache)."""
    from pathlib import Path

    return sum(path.stat().st_size for path in Path(folder).rglob("*") if path.is_file())


def write_results(out, stem: str, result: dict, markdown: str) -> None:
    """OUT/STEM.json and OUT/STEM.md, each written atomically."""
    from pathlib import Path

    from ..formats import contract

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(out / f"{stem}.json", result)
    contract.atomic_write_text(out / f"{stem}.md", markdown)
