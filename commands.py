"""The CLI's verb handlers for training, evaluation and datasets: parsed arguments in, library calls out.

cli.py parses; each function here turns one verb's arguments into calls of the library
and prints the result, so no library function looks at a CLI value. Heavy modules are
imported inside each handler.
"""

from __future__ import annotations

from pathlib import Path

from .errors import SsnrbError
from .vocabulary import AUTO_SIZE


def _described(values: dict | None) -> str:
    return ", ".join(f"{k} {v:.5f}" for k, v in (values or {}).items() if isinstance(v, float))


def run_train_command(args) -> int:
    """``train``: B at one size, or the ``--size auto`` ladder (ml/train/sizing.py)."""
    from .ml.train import distributed

    options = dict(method=args.method, steps=args.steps, minutes=args.minutes, out_dir=args.out, resume=args.resume,
                   device=args.device, seed=args.seed, batch_size=args.batch_size, lr=args.lr,
                   crop=getattr(args, "crop", None), world_weight=getattr(args, "world_weight", None),
                   architecture=getattr(args, "architecture", "glassnet"), base=getattr(args, "base", None))
    if args.size == AUTO_SIZE:
        if distributed.launch_from_environment().distributed:
            raise SsnrbError("--size auto trains its ladder in one process; pick a size (xs, s, m, ...) to train "
                             "with torchrun, or run --size auto without torchrun")
        from .ml.train.sizing import train_auto

        summary = train_auto(args.dataset, **options)
    else:
        from .ml.train.train_generator import train

        summary = train(args.dataset, size=args.size, **options)
    if not distributed.launch_from_environment().is_main:
        return 0  # under torchrun rank 0 reports the run
    described, loss = _described(summary["val"]), summary["train_loss"]
    print(f"trained {summary['method']}/{summary['size']} ({summary['parameters']:,} parameters) to step "
          f"{summary['step']} on {summary['device']} in {summary['seconds']:.0f} s"
          + (f"; last train loss {loss:.5f}" if loss is not None else "; nothing left to train")
          + (f"; val: {described}" if described else ""))
    if "ladder" in summary:
        ladder = summary["ladder"]
        for rung in ladder["rungs"]:
            print(f"  {'*' if rung['chosen'] else ' '} {rung['size']:>2}: val R.L1 {rung['val_r_l1']:.5f} "
                  f"({rung['vs_best']:+.1%} vs best), {rung['parameters']:,} parameters, "
                  f"{rung['flops'] / 1e9:.2f} GFLOP, {rung['ms_per_frame']:.1f} ms/frame")
        print(f"size auto chose {ladder['chosen']} (smallest within {ladder['tolerance']:.0%} of the best val R.L1); "
              f"ladder: {Path(args.out) / 'ladder.json'}")
    print(f"checkpoint: {summary['checkpoint']}\nlog: {summary['log']}")
    return 0


def run_train_renderer_command(args) -> int:
    """``train-renderer``: R on the truth or on a trained B's R-buffers (or GlassNet without one)."""
    from .ml.train.train_renderer import train_renderer

    summary = train_renderer(args.dataset, generator=args.generator, rbuffer_source=args.rbuffer_source,
                             size=args.size, steps=args.steps, minutes=args.minutes, out_dir=args.out,
                             resume=args.resume, device=args.device, seed=args.seed, batch_size=args.batch_size,
                             lr=args.lr)
    described, loss = _described(summary["val"]), summary["train_loss"]
    print(f"trained renderer {summary['method']}/{summary['size']} (R-buffer: {summary['rbuffer_source'] or 'none'}; "
          f"{summary['parameters']:,} parameters) to step {summary['step']} on {summary['device']} in "
          f"{summary['seconds']:.0f} s" + (f"; last train loss {loss:.5f}" if loss is not None else "")
          + (f"; val: {described}" if described else ""))
    print(f"checkpoint: {summary['checkpoint']}\nlog: {summary['log']}")
    return 0


def run_evaluate_command(args) -> int:
    """``evaluate``: the Table-1 report of runs and baselines on a dataset."""
    from .ml.eval.evaluate import evaluate

    report = evaluate(args.runs, args.data, args.out)
    print((Path(args.out) / "table.md").read_text(encoding="utf-8"))
    for name, path in report["files"].items():
        print(f"{name}: {path}")
    return 0


def run_merge_command(args) -> int:
    """``merge``: shard folders written with --shard into one dataset."""
    from .formats.shards import merge_shards

    merge_shards(args.shards, args.out)
    return 0


def run_info_command(args) -> int:
    """``info``: a dataset's summary, every frame checked."""
    from .formats.dataset_info import describe_dataset

    print(describe_dataset(args.dataset))
    return 0



def run_onnx_command(args) -> int:
    """``onnx``: a trained B or R as an ONNX file (the preview's and game engines' format)."""
    from .ml.export.onnx import export_onnx

    path = export_onnx(args.run, args.out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def run_score_command(args) -> int:
    """``score``: R.L1, albedo L1, failure reasons and ms per frame of runs and reference methods on a dataset."""
    from .formats import contract
    from .ml.eval.score import format_scores, score

    if args.json:
        target, dataset = Path(args.json).resolve(), Path(args.dataset).resolve()
        if target == dataset or dataset in target.parents:
            raise SsnrbError(f"--json {args.json}: inside the dataset folder; score never writes into a dataset, "
                             f"choose a path outside {args.dataset}")
    result = score(args.dataset, args.runs, args.method, split=args.split, device=args.device)
    print(format_scores(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        contract.atomic_write_json(args.json, result)
        print(f"json: {args.json}")
    return 0
