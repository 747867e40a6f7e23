"""The CLI's verb handlers: parsed arguments in, library calls out (Blender-side verbs too).

cli.py parses; each function here turns one verb's arguments into calls of the library
and prints the result, so no library function looks at a CLI value. Heavy modules are
imported inside each handler.
"""

from __future__ import annotations

from pathlib import Path

from .errors import SsnrbError
from .vocabulary import AUTO_SIZE

# bench name -> its module in bench/ (each has run(args) -> exit code)
BENCHES = {"export": "export_speed", "pareto": "pareto", "stability": "stability", "tracer": "tracer_speed",
           "base": "analytic_base", "prior": "prior_speed", "stages": "stage_speed",
           "renderer": "renderer_head", "speed": "speed", "upsample": "upsample",
           "training": "training_speed", "preview": "preview_speed", "table1": "table1",
           "eevee": "eevee_sweep", "preview-quality": "preview_quality", "export-memory": "export_memory",
           "gate": "gate", "training-curve": "training_curve", "export-objects": "export_objects",
           "onnx-march": "onnx_march", "train-objects": "train_objects",
           "takeover": "takeover"}


def _described(values: dict | None) -> str:
    return ", ".join(f"{k} {v:.5f}" for k, v in (values or {}).items() if isinstance(v, float))


def _interruptible() -> None:
    """Let SIGINT (Ctrl-C, the Bake's cancel) end training with a checkpoint even where it arrives ignored:
    a process started in the background of a non-interactive shell inherits SIGINT as ignored, and
    Python then never raises KeyboardInterrupt, so the cancel would fall through to SIGKILL."""
    import os
    import signal

    if os.name != "nt" and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def run_train_command(args) -> int:
    """``train``: B at one size, or the ``--size auto`` ladder (ml/train/sizing.py)."""
    _interruptible()
    from .ml.train import distributed

    options = dict(method=args.method, steps=args.steps, minutes=args.minutes, out_dir=args.out, resume=args.resume,
                   device=args.device, seed=args.seed, batch_size=args.batch_size, lr=args.lr,
                   schedule=getattr(args, "schedule", "cosine"), crop=getattr(args, "crop", "auto"),
                   world_weight=getattr(args, "world_weight", None),
                   architecture=getattr(args, "architecture", "glassnet"), base=getattr(args, "base", None),
                   glass_layers=getattr(args, "glass_layers", "auto"))
    from .ml.train.gate import GATED_METHODS, clear_gate, gate_run, stall_rule

    if args.method in GATED_METHODS and not (getattr(args, "no_gate", False) or getattr(args, "full_budget", False)):
        options["stop_when"] = stall_rule(args.dataset, device=args.device)
    if distributed.launch_from_environment().is_main:
        clear_gate(args.out)  # the trained B is about to change: no earlier choice stands for it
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
    if summary.get("stopped"):
        print(f"stopped early: {summary['stopped']}")
    print(f"checkpoint: {summary['checkpoint']}\nlog: {summary['log']}")
    if not getattr(args, "no_gate", False):
        gate = gate_run(args.dataset, args.out, device=args.device)
        for candidate in gate["candidates"]:
            chosen = "*" if candidate["name"] == gate["shipped"] else " "
            numbers = ", ".join(f"{key} {candidate[key]:.4f}" for key in ("albedo_l1", "r_l1")
                                if candidate.get(key) is not None)
            print(f"  {chosen} {candidate['name']:>8} ({candidate['size']}, base {candidate['base']}): val {numbers}")
        print(f"ships {gate['shipped']}: {gate['reason']}; {Path(args.out) / 'shipped.json'}")
    return 0


def run_train_renderer_command(args) -> int:
    """``train-renderer``: R on the truth or on a trained B's R-buffers (or GlassNet without one)."""
    _interruptible()
    from .ml.train.train_renderer import train_renderer

    summary = train_renderer(args.dataset, generator=args.generator, rbuffer_source=args.rbuffer_source,
                             size=args.size, steps=args.steps, minutes=args.minutes, out_dir=args.out,
                             resume=args.resume, device=args.device, seed=args.seed, batch_size=args.batch_size,
                             lr=args.lr, schedule=getattr(args, "schedule", "cosine"), head=getattr(args, "head", None),
                             use_direct=not args.no_direct)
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
    from .ml.deploy.onnx import export_onnx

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


def run_export_command(args, inside_blender: bool = False) -> int:
    """``export``: open the .blend read-only, export with tqdm progress, print a summary."""
    from tqdm import tqdm

    from .ssnrb_addon.dataset_export import ExportSettings, export_scene
    from .ssnrb_addon.scene_file import open_scene

    settings = ExportSettings(out=args.out, preset=args.preset, frames=args.frames, resolution=args.res,
                              texture_scale=args.texture_scale or 4, spp=args.spp,
                              seed=args.seed if args.seed is not None else 0, shard=args.shard,
                              beauty=not args.no_beauty, denoise=args.denoise, reference_spp=args.reference_spp,
                              reference_denoise=args.reference_denoise, tir_reflections=args.tir_reflections)
    settings.resolved()  # option errors before the (slow) file load
    scene, scene_file = open_scene(args.scene, inside_blender)
    if args.seed is None:
        settings.seed = scene.ssnrb.seed
    bar = None

    def progress(done, total, timings):
        nonlocal bar
        if bar is None:  # made here, so that it writes to the terminal export_scene keeps for Python
            bar = tqdm(total=total, unit="frame", desc="export", dynamic_ncols=True)
        bar.set_postfix({k: f"{v:.2f}s" for k, v in timings.items()})
        bar.update(1)
        if done == total:  # while export_scene still holds the terminal's stream for sys.stderr
            bar.close()

    try:
        summary = export_scene(scene, settings, progress=progress, scene_file=scene_file,
                               announce=lambda line: print(line, flush=True))
    finally:
        if bar is not None:
            bar.close()
    print(summary.one_line())
    if summary.log:
        print(f"Blender's output: {summary.log}")
    if summary.seconds_per_call:
        print("median seconds per render call: " +
              ", ".join(f"{k} {v:.3f}" for k, v in summary.seconds_per_call.items()))
    return 0


def run_bake_command(args, inside_blender: bool) -> int:
    """`ssnrb bake`: the same job as the Bake button, waited for, with a line per update."""
    from .ssnrb_addon.bake import plan_scene_bake
    from .ssnrb_addon.scene_file import open_scene

    scene, _ = open_scene(args.scene, inside_blender)
    if args.references:
        scene.ssnrb.bake_references = True  # this session's scene only; the scene's file is not written
    job = plan_scene_bake(scene, args.out, announce=lambda line: print(line, flush=True))
    last = [""]

    def show(status):
        line = status.one_line()
        if line != last[0]:
            print(line, flush=True)
            last[0] = line

    job.start()
    try:
        status = job.wait(on_status=show)
    except KeyboardInterrupt:
        status = job.cancel()
    print(status.message)
    if status.state == "done":
        from .ssnrb_addon.bake_report import report_lines

        print("\n".join(report_lines(job.run)))
    return 0 if status.state == "done" else 1


def run_preview_command(args, inside_blender: bool) -> int:
    """`ssnrb preview`: the same preview, written as an EXR plus a PNG for a quick look."""
    import numpy as np

    from .formats import contract
    from .formats.exr import write_exr
    from .ssnrb_addon.preview import run_preview
    from .ssnrb_addon.scene_file import open_scene

    scene, _ = open_scene(args.scene, inside_blender)
    result = run_preview(scene, args.run, to_images=False, cycles_spp=args.cycles_spp, resolution=args.res or 0,
                         compare=args.eevee, samples=args.samples or 0, shading=args.shading,
                         probe=False if args.no_probe else None)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    channels = {}
    for name, image in (("preview", result.composite), ("eevee", result.eevee),
                        ("refraction", result.refraction)):
        if image is None:  # no --eevee
            continue
        for i, c in enumerate(contract.RGB):
            channels[f"{name}.{c}"] = image[..., i]
    if result.cycles is not None:
        for i, c in enumerate(contract.RGB):
            channels[f"cycles.{c}"] = result.cycles[..., i]
    channels["mask"] = result.mask.astype(np.float32)
    write_exr(out / "preview.exr", channels, lambda name: False)
    from .formats.png import write_png

    tonemap = lambda x: np.clip(x / (1 + x), 0, 1) ** (1 / 2.2)  # noqa: E731
    shown = [result.composite] if result.eevee is None else [result.eevee, result.composite]
    write_png(out / "preview.png", tonemap(np.concatenate(shown, axis=1)))
    layout = "SSNRB" if result.eevee is None else "EEVEE with its refraction on | SSNRB"
    print(f"preview ({result.timing_text()}) -> {out / 'preview.exr'}, {out / 'preview.png'} ({layout})")
    return 0


def run_render_command(args, inside_blender: bool) -> int:
    """`ssnrb render`: the scene's frame range through the preview (ssnrb_addon/render_animation.py)."""
    from .ssnrb_addon.render_animation import AnimationRender, parse_frames
    from .ssnrb_addon.scene_file import open_scene

    scene, _ = open_scene(args.scene, inside_blender)
    job = AnimationRender(scene, args.run, Path(args.out), parse_frames(args.frames, scene), file_format=args.format,
                          cycles_spp=args.cycles_spp, compare=args.eevee, samples=args.samples or 0,
                          video=not args.no_video)
    from tqdm import tqdm

    with tqdm(total=job.total, initial=len(job.skipped), unit="frame", desc="render") as bar:
        while job.render_next() is not None:
            bar.update(1)
    report = job.finish()
    from .formats import contract

    contract.atomic_write_json(Path(args.out) / "render.json", report)
    flicker = report.get("flicker")
    print(f"render: {len(report['rendered'])} frames rendered, {len(report['skipped'])} already there -> {args.out}"
          + (f"; video {report['video']}" if report.get("video") else "")
          + (f"; flicker against Cycles: SSNRB {flicker['ssnrb_vs_cycles']:.4f}, EEVEE {flicker['eevee_vs_cycles']}"
             if flicker and flicker.get("ssnrb_vs_cycles") is not None else ""))
    return 0


def run_package_command(args) -> int:
    """``package``: the extension zips Blender installs, one per platform, wheels bundled."""
    from .extension_zip import build_extension_zips

    for name, path in build_extension_zips(args.out).items():
        print(f"{name}: {path}")
    return 0


def run_lock_command(args) -> int:
    """``lock``: the hash locks of the bundled wheels and of the trainer, from the package index."""
    from .package_locks import lock_everything

    lock_everything()
    return 0


def run_scene_command(args) -> int:
    """``scene new``: a built-in template scene, optionally around the user's mesh."""
    from . import ensure_registered
    from .ssnrb_addon.scenes.builtin import write_template

    ensure_registered()
    print(write_template(args.template, args.out, model=args.model, texture=args.texture, uv_variant=args.uv))
    return 0


def run_demo_command(args) -> int:
    """``demo``: the built-in demo scene, exported, trained and reported."""
    from .ssnrb_addon.demo import run_demo

    return run_demo(args.out, tiny=args.tiny)


def run_bench_command(args) -> int:
    """``bench WHAT``: one benchmark of bench/ (in the source repository only, not in the extension)."""
    from importlib import import_module

    try:
        module = import_module(f".bench.{BENCHES[args.what]}", __package__)
    except ImportError as error:
        if "bench" not in str(error):
            raise
        raise SsnrbError("benchmarks live in the source repository (bench/), not in the installed extension")
    if args.what == "export":
        module.run(args.out)
        return 0
    return module.run(args)
