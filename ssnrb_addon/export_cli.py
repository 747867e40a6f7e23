"""`ssnrb export`: open the .blend read-only, export with tqdm progress, print a summary."""

from __future__ import annotations

from pathlib import Path

from ..errors import SsnrbError


def open_scene(path: str | None, inside_blender: bool):
    """Load the .blend (never saved back); inside Blender without a path, use the open file."""
    import bpy

    from .properties import ensure_attached

    ensure_attached()
    if path is None:
        if not inside_blender:
            raise SsnrbError("give the .blend to export: python -m ssnrb export SCENE.blend --out DIR")
        return bpy.context.scene, bpy.data.filepath or None
    blend = Path(path)
    if not blend.is_file():
        raise SsnrbError(f"scene file {blend} not found")
    if blend.suffix != ".blend":
        raise SsnrbError(f"scene file {blend} is not a .blend file")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()), load_ui=False)
    except RuntimeError as error:
        raise SsnrbError(f"Blender could not open {blend}: {error}")
    return bpy.context.scene, str(blend.resolve())


def run_export_command(args, inside_blender: bool = False) -> int:
    from tqdm import tqdm

    from .export import ExportSettings, export_scene

    settings = ExportSettings(out=args.out, preset=args.preset, frames=args.frames, resolution=args.res,
                              texture_scale=args.texture_scale or 4, spp=args.spp,
                              seed=args.seed if args.seed is not None else 0, shard=args.shard,
                              beauty=not args.no_beauty, denoise=args.denoise)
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
        summary = export_scene(scene, settings, progress=progress, scene_file=scene_file)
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
