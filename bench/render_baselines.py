"""Rendering baselines for the speed-accuracy chart: Cycles at 1..256 spp and EEVEE's
screen-space refraction, timed per frame and scored against a high-spp Cycles reference.

    python -m ssnrb.bench.render_baselines SCENE.blend DATASET [--frames 4] [--out bench/results]

Frames are the dataset's test frames (same camera and scene states the networks are
scored on). Output: render_baselines.json with, per method, median ms/frame and the
image metrics of ml/eval/image_metrics.py (display-referred, as in the evaluation table), and
OUT/references/frame_NNNNNN.exr: the 1024-spp reference of each scored frame (linear RGB,
channels R, G, B), so that ``bench pareto`` scores the networks' images against the very
same reference. ``gbuffer_ms_per_frame``: EEVEE's rasterised G-buffer + screen-texture
render (what the networks need as input, the preview's data render), median of a few warm
renders of the first frame.
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import numpy as np

from .baseline_renders import apply_eevee_variant, beauty_image

SPP_LADDER = (1, 4, 16, 64, 256)
REFERENCE_SPP = 1024
REFERENCES_DIR = "references"
RESULT_FILE = "render_baselines.json"


def reference_path(out, index: int) -> Path:
    """Where run() saves the high-spp reference image of dataset frame ``index``."""
    return Path(out) / REFERENCES_DIR / f"frame_{index:06d}.exr"


def _gbuffer_ms(scene, roles, manifest: dict, repeats: int) -> float:
    """Median ms of EEVEE's G-buffers + lit image of the current view (the preview's renders, its EEVEE
    comparison left out)."""
    from ..ssnrb_addon import render_modes
    from ..ssnrb_addon.render import FrameRenderer, RenderJob
    from ..ssnrb_addon.scratch import Scratch
    from ..ml.eval.timing import median_ms

    settings = manifest["settings"]
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, roles, [1.0 - v for v in manifest["bounds"]["min"]])
        render_modes.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, roles, RenderJob(settings["resolution"], settings["texture_scale"], 1,
                                                                   False, False, engine="BLENDER_EEVEE"), [0.0, 0.0, 0.0])
        # one warm-up call (shaders), then the median of ``repeats``
        return median_ms(lambda: renderer.render_preview(compare=False, samples=1), repeats, warmup=1)


def run(blend: str, dataset: str, frames: int = 4, out: str = "bench/results", taa_samples: int = 16,
        gbuffer_repeats: int = 3, spp_ladder=SPP_LADDER, eevee: bool = True, denoise: bool | None = None,
        eevee_best: dict | None = None) -> dict:
    """Render and score the baselines (see the module docstring); ``spp_ladder`` and ``eevee`` choose the rows.

    ``eevee_best``: row name -> settings of bench/eevee_sweep.py (its best by FLIP and by T.L1), each
    rendered as one more EEVEE row beside ``eevee_ssr``.

    Leaving EEVEE out (``eevee=False``, with ``gbuffer_repeats=0``) keeps the run to Cycles,
    which a small test renders in seconds; EEVEE's first render compiles its shaders.
    ``denoise``: Cycles' denoiser on every Cycles row and the reference; None keeps the
    scene's own setting (Blender's default is on). The result says which (``cycles_denoising``).
    """
    import bpy
    import torch

    from ..formats import contract
    from ..formats.exr import write_exr
    from ..formats.frames import read_gbuffer
    from ..ml.eval.image_metrics import frame_metrics
    from ..ssnrb_addon import apply_state, render_modes, roles as roles_module
    from ..ssnrb_addon.scene_file import open_scene
    from ..ssnrb_addon.render import FrameRenderer, RenderJob, eevee_refraction_at_best
    from ..ssnrb_addon.sampling import sample_state
    from ..ssnrb_addon.scratch import Scratch

    manifest = contract.read_manifest(dataset)
    indices = (contract.frames_of_split(manifest, "test") or contract.done_frames(manifest))[:frames]
    scene, _ = open_scene(blend, inside_blender=False)
    roles = roles_module.gather_roles(scene)
    resolution = manifest["settings"]["resolution"]
    results: dict = {"resolution": resolution, "frames": indices, "reference_spp": REFERENCE_SPP,
                     "eevee_taa_samples": taa_samples if eevee else None, "dataset": str(dataset),
                     "content_hash": manifest["scene"].get("content_hash"),
                     "references": {str(i): str(reference_path(out, i).relative_to(out)) for i in indices},
                     "note": "EEVEE runs on whatever OpenGL this machine has; on a CPU-only machine that is "
                             "Mesa llvmpipe (software), far slower than on any GPU",
                     "machine": platform.processor() or platform.machine(), "methods": {}}
    rows: dict[str, list] = {}
    with Scratch() as scratch:
        apply_state.remember_transforms(scratch, scene, roles)
        render_modes.instrument_objects(scratch, scene, roles, [0.0, 0.0, 0.0])
        render_modes.instrument_world(scratch, scene)
        if denoise is not None:  # before the renderer, which restores this for each beauty render
            scratch.set(scene.cycles, "use_denoising", denoise)
        results["cycles_denoising"] = bool(scene.cycles.use_denoising)
        renderer = FrameRenderer(scratch, scene, roles, RenderJob(resolution, 1, 1, True, False), [0.0, 0.0, 0.0])
        scratch.set(scene.eevee, "taa_render_samples", taa_samples)
        results["eevee_settings"] = eevee_refraction_at_best(scratch, scene)
        for material in bpy.data.materials:
            if material.name.startswith("ssnrb_glass_"):
                scratch.set(material, "thickness_mode", "SPHERE")
        results["eevee_settings"]["thickness_mode"] = "SPHERE"
        results["eevee_best_settings"] = eevee_best or {}
        for index in indices:
            apply_state.apply_state(scene, roles, sample_state(roles.variation, manifest["settings"]["base_seed"], index))
            gbuffer = read_gbuffer(dataset, index, manifest, [f"glass{g['slot']}.coverage" for g in manifest["glass"]])
            glass = np.maximum.reduce([gbuffer[f"glass{g['slot']}.coverage"] for g in manifest["glass"]]) > 0.5
            mask = torch.from_numpy(glass[None].astype(np.float32))
            reference, _ = beauty_image(renderer, scene, REFERENCE_SPP, "CYCLES")
            reference_path(out, index).parent.mkdir(parents=True, exist_ok=True)
            write_exr(reference_path(out, index), {c: reference[..., k] for k, c in enumerate("RGB")})
            as_tensor = lambda image: torch.from_numpy(image.transpose(2, 0, 1).copy())  # noqa: E731
            candidates = [(f"cycles_{spp}spp", spp, "CYCLES") for spp in spp_ladder]
            if eevee:
                candidates.append(("eevee_ssr", 1, "BLENDER_EEVEE"))
                candidates += [(name, 1, "BLENDER_EEVEE") for name in (eevee_best or {})]
            for name, spp, engine in candidates:
                with Scratch() as variant:
                    if name in (eevee_best or {}):
                        apply_eevee_variant(variant, scene, roles, eevee_best[name])
                    beauty_image(renderer, scene, spp, engine)  # warm: BVH, shaders
                    image, seconds = beauty_image(renderer, scene, spp, engine)
                metrics = frame_metrics(as_tensor(reference), as_tensor(image), mask)
                rows.setdefault(name, []).append({"ms": seconds * 1e3, **metrics})
    for name, values in rows.items():
        summary = {"ms_per_frame": float(np.median([v["ms"] for v in values]))}
        for key in values[0]:
            if key != "ms" and values[0][key] is not None:
                summary[key] = float(np.mean([v[key] for v in values]))
        results["methods"][name] = summary
        print(f"{name:>16}: {summary['ms_per_frame']:8.1f} ms/frame, T.L1 {summary.get('t_l1', float('nan')):.4f}, "
              f"FLIP {summary.get('flip', float('nan')):.4f}")
    if gbuffer_repeats > 0:
        apply_state.apply_state(scene, roles, sample_state(roles.variation, manifest["settings"]["base_seed"],
                                                           indices[0]))
        results["gbuffer_ms_per_frame"] = _gbuffer_ms(scene, roles, manifest, gbuffer_repeats)
        print(f"{'eevee g-buffers':>16}: {results['gbuffer_ms_per_frame']:8.1f} ms/frame")
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    contract.atomic_write_json(path / RESULT_FILE, results)
    print(f"wrote {path / RESULT_FILE}")
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene")
    parser.add_argument("dataset")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--taa-samples", type=int, default=16, help="EEVEE's TAA samples per frame (default 16)")
    parser.add_argument("--gbuffer-repeats", type=int, default=3,
                        help="timed EEVEE G-buffer renders (0: skip that timing)")
    parser.add_argument("--eevee-best", help="JSON: row name -> bench/eevee_sweep.py settings, more EEVEE rows")
    args = parser.parse_args(argv)
    from .. import ensure_registered

    ensure_registered()
    import json

    run(args.scene, args.dataset, args.frames, args.out, args.taa_samples, args.gbuffer_repeats,
        eevee_best=json.loads(args.eevee_best) if args.eevee_best else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
