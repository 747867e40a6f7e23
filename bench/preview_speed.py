"""The Blender preview's seconds, first and later clicks, at 64, 128 and 256 px, with and without EEVEE's comparison.

    python -m ssnrb bench preview [--work bench/work] [--out bench/results]   -> preview_speed.{json,md}

Each size runs in a fresh Python, as a new Blender session would: it imports bpy, opens the bunny
scene and previews the camera view (ssnrb_addon.preview.run_preview, the Preview button's call)
three times with the EEVEE comparison and then twice without it, with the B that ``bench speed``
trains (ssnrb-analytic/s; its generator.onnx written here). EEVEE compiles its shaders in each
fresh process; Mesa's own disk cache of compiled programs persists between processes, for an
artist as here. Per preview: wall seconds and the preview's own stages.
"""

from __future__ import annotations

import json
import sys

from .stats import machine_facts, write_results

RESOLUTIONS = (64, 128, 256)
WITH_COMPARISON, WITHOUT_COMPARISON = 3, 2
CHILD_MARK = "PREVIEW_SECONDS "


def _child(blend: str, run: str, resolution: int) -> None:
    """In a fresh process: the previews of one size; prints CHILD_MARK + JSON."""
    import time

    from ..ssnrb_addon.preview import run_preview
    from ..ssnrb_addon.scene_file import open_scene

    scene, _ = open_scene(blend, False)
    previews = []
    for compare in [True] * WITH_COMPARISON + [False] * WITHOUT_COMPARISON:
        start = time.perf_counter()
        result = run_preview(scene, run, to_images=True, resolution=resolution, compare=compare)
        previews.append({"compare": compare, "seconds": time.perf_counter() - start,
                         "milliseconds": result.milliseconds, "shape": list(result.composite.shape[:2])})
    print(CHILD_MARK + json.dumps(previews), flush=True)


def run_bench(work_root=None, out="bench/results", progress=print) -> dict:
    from ..ml.deploy.onnx import export_onnx
    from . import pareto
    from .speed import _runs
    from .workspace import DEFAULT_WORK, Workspace, child_result

    work = Workspace(work_root or DEFAULT_WORK, progress=progress)
    runs, _, _ = _runs(work)
    run = runs["ssnrb-analytic/s"]
    export_onnx(run)
    blend = work.scene(pareto.SCENE)
    sizes = {}
    for resolution in RESOLUTIONS:
        progress(f"preview at {resolution} px (fresh process)")
        sizes[str(resolution)] = child_result(__name__, [blend, run, resolution], CHILD_MARK,
                                              f"the preview's Blender process at {resolution} px")
    result = {"machine": machine_facts(gl="Mesa llvmpipe (software)"), "scene": pareto.SCENE,
              "run": "ssnrb-analytic/s (bench speed's B)", "sizes": sizes}
    write_results(out, "preview_speed", result, format_markdown(result))
    return result


def format_markdown(result: dict) -> str:
    lines = ["# Preview seconds (bunny scene, ssnrb-analytic/s B, software GL)", "",
             "Each size in a fresh process: three clicks of Preview with the EEVEE comparison, then two without "
             "(so the first click without it is not that process's first); seconds per click, and its EEVEE and "
             "network shares in ms.", "",
             "| px | comparison | 1st s | 2nd s | 3rd s | EEVEE ms (2nd) | prior + B + lookup ms (2nd) |",
             "|---|---|---|---|---|---|---|"]
    for resolution, previews in result["sizes"].items():
        for compare in (True, False):
            chosen = [p for p in previews if p["compare"] == compare]
            seconds = [f"{p['seconds']:.2f}" for p in chosen] + ["-"] * (3 - len(chosen))
            second = chosen[1]["milliseconds"]
            network = second.get("prior", 0.0) + second["B + projection + lookup"]
            lines.append(f"| {resolution} | {'on' if compare else 'off'} | {' | '.join(seconds)} | "
                         f"{second['eevee']:.0f} | {network:.0f} |")
    return "\n".join(lines + [""])


def run(args) -> int:
    result = run_bench(getattr(args, "work", None), args.out)
    print(format_markdown(result))
    return 0


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2], int(sys.argv[3]))
