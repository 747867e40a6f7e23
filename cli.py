"""One argument parser for ``python -m ssnrb`` and ``blender -b scene.blend -c ssnrb``.

Each verb is a thin call into an importable function; heavy modules (bpy, torch) are
imported only by the verb that needs them, so ``--help`` is instant everywhere.
"""

from __future__ import annotations

import argparse
import sys

from .commands import BENCHES
from .errors import SsnrbError

from .vocabulary import (ARCHITECTURES, GLASS_LAYER_MODES, PEELS_ABOVE_OBJECTS, GENERATOR_BASES, GENERATOR_METHODS, LR_SCHEDULES, PRESETS, RBUFFER_SOURCES,
    RENDERER_HEADS, SCENE_TEMPLATES, SIZES, TRAIN_SIZES)


def _shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard expects i/N such as 0/4, got {text!r}")
    if count < 1 or not 0 <= index < count:
        raise argparse.ArgumentTypeError(f"--shard {text}: need 0 <= i < N")
    return index, count


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _crop_size(text: str) -> int | str | None:
    """--crop: N pixels, 0 for full frames (None), or auto."""
    if text == "auto":
        return text
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a crop size in pixels, 0 or auto, got {text}")
    return value or None


def _learning_rate_arguments(p: argparse.ArgumentParser) -> None:
    """--lr and --schedule, the same for B's and R's trainers (ml/train/loop.learning_rate)."""
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate (onecycle: its peak)")
    p.add_argument("--schedule", choices=LR_SCHEDULES, default="cosine",
                   help="learning-rate schedule: cosine (warm-up, cosine decay to lr/10; the default) or onecycle "
                        "(rise to lr over 30 %% of the steps, fall to lr/2.5e5, as torch's OneCycleLR; needs --steps)")


def build_parser(inside_blender: bool = False, prog: str | None = None) -> argparse.ArgumentParser:
    prog = "blender -b SCENE.blend -c ssnrb" if inside_blender else (prog or "python -m ssnrb")
    parser = argparse.ArgumentParser(
        prog=prog,
        description="SSNRB: bake neural screen-space refraction for glass in Blender scenes.",
    )
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)

    scene_help = "the .blend to read (never modified); inside Blender, defaults to the open file"
    p = verbs.add_parser("export", help="render a Cycles dataset (G-buffers, glass layers, refraction targets)")
    p.add_argument("scene", nargs="?" if inside_blender else None, help=scene_help)
    p.add_argument("--out", required=True, help="dataset folder (created; re-running resumes)")
    p.add_argument("--preset", choices=tuple(PRESETS), default="draft", help="defaults for frames/res/spp (default: draft)")
    p.add_argument("--frames", type=_positive_int, help="number of frames")
    p.add_argument("--res", type=_positive_int, help="square resolution in pixels")
    p.add_argument("--texture-scale", type=_positive_int, help="screen texture is K times the resolution (default 4)")
    p.add_argument("--spp", type=_positive_int, help="samples per pixel of the beauty render")
    p.add_argument("--seed", type=int, help="base seed of the scene-variation sampler (default: the scene's)")
    p.add_argument("--shard", type=_shard, default=(0, 1), help="render only frames with index %% N == i")
    p.add_argument("--no-beauty", action="store_true", help="skip the path-traced beauty image")
    p.add_argument("--denoise", action="store_true", help="denoise the beauty with OpenImageDenoise")
    p.add_argument("--reference-spp", type=int, help="samples of the test frames' reference beauty, which evaluate "
                   "scores against (default: the preset's, 1024; 0: none); added to a finished dataset on a re-run")
    p.add_argument("--reference-denoise", action="store_true", help="denoise the reference beauty")
    p.add_argument("--tir-reflections", type=int, help="total internal reflections a refraction target follows "
                   "inside the glass (gems: 8; default: the scene's SSNRB setting, 0 = the first ends the path)")

    p = verbs.add_parser("merge", help="merge shard folders written with --shard into one dataset")
    p.add_argument("shards", nargs="+", help="dataset folders of the shards")
    p.add_argument("--out", required=True, help="merged dataset folder")

    p = verbs.add_parser("info", help="summarise a dataset folder and check every frame")
    p.add_argument("dataset")

    p = verbs.add_parser("train", help="train the R-buffer generator B on a dataset")
    p.add_argument("dataset")
    p.add_argument("--method", choices=GENERATOR_METHODS, default="ssnrb")
    p.add_argument("--size", choices=TRAIN_SIZES, default="s", help="none: no network, the prior alone (no "
                   "training); auto: the smallest of none, xs, s, m within 5%% of the best val R.L1")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=_positive_int)
    budget.add_argument("--minutes", type=float)
    p.add_argument("--out", required=True, help="run folder (checkpoints, log)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's last checkpoint")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, mps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=_positive_int, default=4)
    _learning_rate_arguments(p)
    p.add_argument("--crop", type=_crop_size, default="auto",
                   help="train on N x N crops around glass pixels (validation stays on full frames); 0: full frames; "
                        "default: half the frame's side from 64 px up, full frames below (chosen by measurement: "
                        "3.5x faster than full frames at the same validation error, at 64 px)")
    p.add_argument("--world-weight", type=float,
                   help="weight of the world-position term (ssnrb, hybrid; default: the method's, see ml/models/losses.py)")
    p.add_argument("--base", choices=GENERATOR_BASES,
                   help="what the head's offset is added to: analytic (the image-space refraction prior; the default "
                        "for ssnrb, hybrid and screen), opaque (the pixel's opaque point; ssnrb, hybrid) or none")
    p.add_argument("--architecture", choices=ARCHITECTURES, default="glassnet",
                   help="B's layout: glassnet (ours) or crystalnet (the peer: three decoders; --method uv only)")
    p.add_argument("--glass-layers", choices=GLASS_LAYER_MODES, default="auto",
                   help="how B reads several glass objects: peels (packed by depth, one pass of its per-layer net per "
                        "overlapping front), objects (one pass per glass object) or auto (the default: peels above "
                        f"{PEELS_ABOVE_OBJECTS} glass objects)")
    p.add_argument("--no-gate", action="store_true",
                   help="ship the trained B as it is; by default the run ships whichever of the trained B, the prior "
                        "alone and refraction ignored scores best on val (RUN/shipped.json; ml/train/gate.py)")
    p.add_argument("--full-budget", action="store_true",
                   help="spend the whole budget; by default (with the gate) a B on the analytic base that is no "
                        "better than the prior on val by step 400 stops there, since the gate would ship the prior")

    p = verbs.add_parser("train-renderer", help="train the neural renderer R (GlassNet layout) on a dataset")
    p.add_argument("dataset")
    p.add_argument("--generator", help="run folder of a trained B whose R-buffer feeds R; omit for glassnet")
    p.add_argument("--rbuffer-source", choices=RBUFFER_SOURCES, default="predicted",
                   help="train R on the ground-truth R-buffer or on B's predictions")
    p.add_argument("--head", choices=RENDERER_HEADS,
                   help="R's output: factored (textures times predicted shading, plus an added term; the default) "
                        "or direct (the image itself; the ablation)")
    p.add_argument("--no-direct", action="store_true",
                   help="leave out R's direct-light input (the exported Diffuse Direct pass; the ablation)")
    p.add_argument("--size", choices=SIZES, default="s")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=_positive_int)
    budget.add_argument("--minutes", type=float)
    p.add_argument("--out", required=True)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=_positive_int, default=4)
    _learning_rate_arguments(p)

    p = verbs.add_parser("onnx", help="export a trained B or R run as ONNX (the preview's and game engines' network)")
    p.add_argument("run", help="run folder (its latest checkpoint) or a checkpoint .json")
    p.add_argument("--out", help="the .onnx to write (default: RUN/generator.onnx, or RUN/renderer.onnx for R)")

    p = verbs.add_parser("evaluate", help="compare trained runs and baselines on a dataset")
    p.add_argument("runs", nargs="+")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)

    p = verbs.add_parser("score", help="R.L1, albedo L1, failure reasons and ms/frame of B runs and reference "
                                       "methods on a dataset")
    p.add_argument("dataset")
    p.add_argument("runs", nargs="*", help="run folders (or checkpoints) of trained B")
    p.add_argument("--method", action="extend", nargs="+", choices=("analytic", "identity", "oracle"),
                   help="reference methods to score (default: all three)")
    p.add_argument("--split", default="test", help="train, val or test (default: test)")
    p.add_argument("--json", help="also write the result to this JSON file (outside the dataset)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")

    p = verbs.add_parser("scene", help="build scenes")
    scene_verbs = p.add_subparsers(dest="scene_verb", required=True)
    s = scene_verbs.add_parser("new", help="write a built-in template scene, optionally around your mesh")
    s.add_argument("--template", choices=SCENE_TEMPLATES, default="bunny")
    s.add_argument("--model", help="your mesh (.obj, .ply, .glb) in place of the textured model")
    s.add_argument("--texture", help="an image for the model (default: a fine checkerboard)")
    s.add_argument("--uv", choices=("atlas", "smooth"), default="atlas",
                   help="UV map to render: an xatlas atlas (many charts) or a smooth projection")
    s.add_argument("--out", required=True, help="the .blend to write")

    p = verbs.add_parser("demo", help="build the demo scene, export, train and report")
    p.add_argument("--out", default="demo_output")
    p.add_argument("--tiny", action="store_true", help="a few-minute variant for CI")

    p = verbs.add_parser("bake", help="export then train in child processes, as the Bake button does")
    p.add_argument("scene", nargs="?" if inside_blender else None, help=scene_help)
    p.add_argument("--out", help="bake folder (dataset/ and run/ inside); default: the scene's SSNRB output")
    p.add_argument("--references", action="store_true", help="also render the test frames' 1024-spp reference "
                   "beauty (for evaluate and score against Cycles; the bake itself never reads it)")

    p = verbs.add_parser("preview", help="EEVEE G-buffers + trained B: reconstructed refraction")
    p.add_argument("scene", nargs="?" if inside_blender else None, help=scene_help)
    p.add_argument("--run", required=True, help="run folder of a trained B (a bake's run/)")
    p.add_argument("--out", required=True, help="folder for preview.exr and preview.png")
    p.add_argument("--cycles-spp", type=int, default=0, help="also render Cycles at this many samples to compare")
    p.add_argument("--res", type=_positive_int, help="the preview's larger side in pixels, in the render's aspect "
                   "(default: the scene's render size times its percentage)")
    p.add_argument("--samples", type=_positive_int, help="EEVEE's samples for the lit image and the comparison "
                   "(default: the scene's SSNRB Preview Samples, else its EEVEE render samples)")
    p.add_argument("--shading", choices=("glass", "lookup"), default="glass", help="glass: Fresnel, tint, "
                   "absorption and roughness (default); lookup: the bare refracted lookup, to compare")
    p.add_argument("--eevee", action="store_true", help="also render EEVEE with its own refraction (about two thirds "
                   "of the time) and composite SSNRB over it; without it SSNRB is composited over the lit glass-free "
                   "image")
    p.add_argument("--no-eevee", action="store_true", help=argparse.SUPPRESS)  # the default since 2026-12-24
    p.add_argument("--no-probe", action="store_true", help="no scene probe: the rays that leave the screen see the "
                   "world, or a blurred guess on screen (default: the scene's Scene Probe setting)")

    p = verbs.add_parser("render", help="Render Animation with SSNRB: the frame range through the preview, as an "
                                        "image sequence (and a video where Blender has FFmpeg)")
    p.add_argument("scene", nargs="?" if inside_blender else None, help=scene_help)
    p.add_argument("--run", required=True, help="run folder of a trained B (a bake's run/)")
    p.add_argument("--out", required=True, help="folder for ssnrb_FFFF.png|exr (finished frames are skipped)")
    p.add_argument("--frames", help="A-B, or one frame (default: the scene's frame range)")
    p.add_argument("--format", choices=("png", "exr"), default="png", help="png (display-mapped, default) or exr "
                   "(linear)")
    p.add_argument("--cycles-spp", type=int, default=0, help="also render Cycles at this many samples per frame and "
                   "report the flicker along the camera path against it (OUT/flicker.json)")
    p.add_argument("--samples", type=_positive_int, help="EEVEE's samples (default as preview)")
    p.add_argument("--eevee", action="store_true", help="also render EEVEE with its own refraction per frame and "
                   "composite SSNRB over it (glass shadows); without it, over the lit glass-free image")
    p.add_argument("--no-eevee", action="store_true", help=argparse.SUPPRESS)  # the default since 2026-12-24
    p.add_argument("--no-video", action="store_true", help="no OUT/ssnrb.mp4 from the PNG frames")

    p = verbs.add_parser("bench", help="benchmarks (results as JSON and PNG under bench/results)")
    p.add_argument("what", choices=tuple(BENCHES))
    p.add_argument("--out", default="bench/results")
    p.add_argument("--work", help="work folder of scenes, datasets and runs (default: bench/work)")
    p.add_argument("--steps", type=_positive_int, help="pareto, stability, base, renderer, table1: training steps per network (default 500); "
                   "gate, training-curve, takeover: the Bake's (2000)")
    p.add_argument("--frames", type=_positive_int, help="pareto, eevee: test frames scored (default 4); export-memory: "
                   "frames exported, a multiple of 50 (default 1000); export-objects: frames per export (default 5); "
                   "train-objects: frames exported (default 40)")
    p.add_argument("--seeds", type=_positive_int,
                   help="base, renderer, table1, gate, training-curve, takeover: training seeds per row (default 3)")
    p.add_argument("--scenes", nargs="+", help="base, table1: only these scenes (default: bunny buddha hemisphere); "
                   "preview-quality, gate, training-curve: these templates (default: preview-quality bunny buddha "
                   "hemisphere tinted frosted, the others every template; gate also the stability cases' scenes "
                   "offscreen occluded tir layers5, its default too); takeover: templates (default bunny buddha gem)")
    p.add_argument("--samples", type=_positive_int, help="preview-quality: EEVEE's TAA samples (default 16)")
    p.add_argument("--rows", nargs="+", help="base: only these rows, e.g. ssnrb-analytic screen-analytic; "
                   "preview-quality: ssnrb_shaded and/or ssnrb_r, merged into the earlier results")
    p.add_argument("--counts", type=_positive_int, nargs="+", help="export-objects, train-objects: numbers of "
                   "glass objects (default 1 10 50)")
    p.add_argument("--res", type=_positive_int, help="table1: image side in pixels (default: the draft preset's 64; "
                   "another size exports the draft's frames at it and writes table1_RES); export-objects, "
                   "train-objects: the frames' side (default 64)")

    p = verbs.add_parser("package", help="build the extension zips Blender installs (one per platform, with the "
                                         "manifest's wheels, downloaded into wheels/ first)")
    p.add_argument("--out", default="dist", help="output folder (default: dist)")

    verbs.add_parser("lock", help="after a version change in requirements.lock: re-record from the package index "
                                  "the sha256 of every bundled wheel (wheel_hashes.toml, the manifest's wheel "
                                  "names) and of every file Set up trainer installs (ssnrb_addon/trainer_lock.toml)")
    return parser


# verb -> its handler in commands.py; the Blender-side verbs also learn whether they run inside Blender
HANDLERS = {"package": "run_package_command", "lock": "run_lock_command", "export": "run_export_command", "merge": "run_merge_command",
            "info": "run_info_command", "preview": "run_preview_command", "bake": "run_bake_command",
            "scene": "run_scene_command", "demo": "run_demo_command", "bench": "run_bench_command",
            "train": "run_train_command", "train-renderer": "run_train_renderer_command",
            "evaluate": "run_evaluate_command", "onnx": "run_onnx_command", "score": "run_score_command",
            "render": "run_render_command"}
BLENDER_VERBS = ("export", "preview", "bake", "render")


def _run(args: argparse.Namespace, inside_blender: bool) -> int:
    from . import commands

    handler = getattr(commands, HANDLERS[args.verb])
    return handler(args, inside_blender) if args.verb in BLENDER_VERBS else handler(args)


def main(argv: list[str] | None = None, inside_blender: bool = False, prog: str | None = None) -> int:
    parser = build_parser(inside_blender, prog)
    try:
        args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exit_:  # --help and usage errors: return the code, never exit Blender
        return int(exit_.code or 0)
    try:
        return _run(args, inside_blender)
    except SsnrbError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as error:
        if error.name in ("torch", "bpy", "OpenEXR", "safetensors", "onnx", "onnxruntime"):
            print(f"error: this command needs the Python module {error.name!r}; run it through ./run "
                  f"(which builds .venv) or install it into this interpreter", file=sys.stderr)
            return 1
        raise


def console_main() -> int:
    """The ``ssnrb`` command that ``pip install .`` puts on PATH (pyproject.toml)."""
    return main(prog="ssnrb")
