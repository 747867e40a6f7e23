"""EEVEE's own refraction at its fairest: a sweep of its settings, scored like every other row.

    python -m ssnrb bench eevee [--work bench/work] [--out bench/results] [--frames 4]
        -> eevee_sweep.{json,md}

On the bunny draft's first test frames, against each frame's 1024-spp reference beauty (the
dataset's reference.exr, as Table 1), EEVEE renders with ray-traced refraction on
(render.eevee_refraction_at_best: screen tracing at full resolution, the glass ray-traced and
dithered) and each of: the proxy-thickness shape (SPHERE, SLAB), the thickness's source (EEVEE's
own from the object, from the shadow map, or the object's largest dimension fed to the material
output's Thickness), the screen-trace quality and EEVEE's ray denoiser, and TAA samples 1, 16, 64.
Per setting: L1, FLIP, T.L1 (ml/eval/image_metrics, display images) and ms per frame (warm, the
median over the frames, software GL here). The best setting by FLIP and by T.L1 is named.
"""

from __future__ import annotations

import sys
import time

from .stats import machine_facts, write_results

DATASET, SCENE = "bunny_draft", "bunny"
DEFAULT_FRAMES = 4
BASE = {"thickness_mode": "SPHERE", "thickness": "auto", "trace_quality": 0.25, "denoise": True, "taa": 16}
VARIANTS = {
    "sphere, auto thickness, TAA 16": {},
    "slab, auto thickness, TAA 16": {"thickness_mode": "SLAB"},
    "sphere, thickness from shadow": {"thickness": "shadow"},
    "sphere, thickness = object size": {"thickness": "object"},
    "slab, thickness = object size": {"thickness_mode": "SLAB", "thickness": "object"},
    "sphere, trace quality 1.0": {"trace_quality": 1.0},
    "sphere, ray denoiser off": {"denoise": False},
    "sphere, TAA 1": {"taa": 1},
    "sphere, TAA 64": {"taa": 64},
}
CHILD_MARK = "EEVEE_SWEEP "


def _child(blend: str, dataset: str, frames: int) -> None:
    """In a Blender (bpy) process: every variant on every frame; prints CHILD_MARK + JSON {name: row} per variant."""
    import json

    import numpy as np
    import torch

    from ..formats import contract
    from ..ml.data.renderer_frames import load_reference
    from ..ml.eval.image_metrics import frame_metrics
    from ..formats.frames import read_gbuffer
    from ..ssnrb_addon import apply_state, render_modes, roles as roles_module
    from .. import ensure_registered
    from ..ssnrb_addon.render import FrameRenderer, RenderJob
    from ..ssnrb_addon.sampling import sample_state
    from ..ssnrb_addon.scene_file import open_scene
    from ..ssnrb_addon.scratch import Scratch
    from .baseline_renders import apply_eevee_variant, beauty_image

    ensure_registered()
    manifest = contract.read_manifest(dataset)
    references = {i: load_reference(dataset, i) for i in contract.frames_of_split(manifest, contract.REFERENCE_SPLIT)}
    indices = [i for i, reference in references.items() if reference is not None][:frames]
    masks = {}  # each frame's EXRs decoded once, not once a setting
    for index in indices:
        gbuffer = read_gbuffer(dataset, index, manifest, [f"glass{g['slot']}.coverage" for g in manifest["glass"]])
        glass = np.maximum.reduce(list(gbuffer.values())) > 0.5
        masks[index] = torch.from_numpy(glass[None].astype(np.float32))
    scene, _ = open_scene(blend, inside_blender=False)
    roles = roles_module.gather_roles(scene)
    resolution = manifest["settings"]["resolution"]
    with Scratch() as scratch:
        apply_state.remember_transforms(scratch, scene, roles)
        render_modes.instrument_objects(scratch, scene, roles, [0.0, 0.0, 0.0])
        render_modes.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, roles, RenderJob(resolution, 1, 1, True, False), [0.0, 0.0, 0.0])
        for name, change in VARIANTS.items():
            values = []
            with Scratch() as variant:
                record = apply_eevee_variant(variant, scene, roles, {**BASE, **change})
                for index in indices:
                    apply_state.apply_state(scene, roles, sample_state(roles.variation,
                                                                       manifest["settings"]["base_seed"], index))
                    beauty_image(renderer, scene, 1, "BLENDER_EEVEE")  # warm
                    image, seconds = beauty_image(renderer, scene, 1, "BLENDER_EEVEE")
                    metrics = frame_metrics(torch.from_numpy(references[index]).double(),
                                            torch.from_numpy(image.transpose(2, 0, 1).copy()).double(), masks[index])
                    values.append({"ms": seconds * 1e3, **{k: v for k, v in metrics.items() if v is not None}})
            row = {"settings": record, "frames": indices, "ms_per_frame": float(np.median([v["ms"] for v in values])),
                   **{key: float(np.mean([v[key] for v in values])) for key in ("l1", "flip", "t_l1", "ssim")}}
            print(CHILD_MARK + json.dumps({name: row}), flush=True)  # one line a setting: progress, and kept


def run_bench(work_root=None, out="bench/results", frames: int = DEFAULT_FRAMES, progress=print) -> dict:
    import json

    from .workspace import DEFAULT_WORK, Workspace, child_lines, run_logged, ssnrb_command

    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    blend = work.scene(SCENE)
    data = work.dataset(blend, DATASET, "draft")
    from .table1 import _needs_references

    if _needs_references(data):
        run_logged(ssnrb_command("export", blend, "--out", data, "--preset", "draft"),
                   data.parent / f"{data.name}.references.log", threads=2)
    started = time.monotonic()
    progress(f"EEVEE sweep: {len(VARIANTS)} settings x {frames} frames")
    rows = {}
    for line in child_lines(__name__, [blend, data, frames], CHILD_MARK, "the EEVEE sweep's Blender process"):
        rows.update(json.loads(line))
        progress(f"EEVEE sweep: {next(iter(json.loads(line)))} done ({len(rows)}/{len(VARIANTS)})")
    result = {"machine": machine_facts(gl="Mesa llvmpipe (software)"), "dataset": DATASET,
              "reference": "each test frame's 1024-spp reference beauty (export --reference-spp)",
              "seconds": round(time.monotonic() - started, 1), "rows": rows,
              "best_flip": min(rows, key=lambda name: rows[name]["flip"]),
              "best_t_l1": min(rows, key=lambda name: rows[name]["t_l1"])}
    write_results(out, "eevee_sweep", result, format_markdown(result))
    return result


def best_settings(out="bench/results") -> dict | None:
    """bench pareto's extra EEVEE rows: {'eevee_best_flip': settings, 'eevee_best_t_l1': settings} of the last
    sweep in ``out`` (one row when both are the same setting), None before any sweep."""
    import json
    from pathlib import Path

    path = Path(out) / "eevee_sweep.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text(encoding="utf-8"))
    keep = {key: {k: v for k, v in result["rows"][result[f"best_{key}"]]["settings"].items() if k in BASE}
            for key in ("flip", "t_l1")}
    if keep["flip"] == keep["t_l1"]:
        return {"eevee_best": keep["flip"]}
    return {f"eevee_best_{key}": settings for key, settings in keep.items()}


def format_markdown(result: dict) -> str:
    lines = ["# EEVEE's refraction, settings swept (bunny draft, 64 px, against 1024-spp references)", "",
             "Ray tracing on, screen-traced at full resolution, glass ray-traced and dithered "
             "(render.eevee_refraction_at_best), then each row's change; software GL.", "",
             "| setting | L1 | FLIP | T.L1 | SSIM | ms/frame |", "|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        marks = [m for m, key in (("best FLIP", "best_flip"), ("best T.L1", "best_t_l1")) if result[key] == name]
        label = name + (f" (**{', '.join(marks)}**)" if marks else "")
        lines.append(f"| {label} | {row['l1']:.4f} | {row['flip']:.4f} | {row['t_l1']:.4f} | {row['ssim']:.4f} | "
                     f"{row['ms_per_frame']:.0f} |")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out, frames=args.frames or DEFAULT_FRAMES)
    print(format_markdown(result))
    return 0


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2], int(sys.argv[3]))
