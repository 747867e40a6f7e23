"""bench preview-quality: the image Preview Refraction shows, against Cycles, beside what an artist would use instead.

Per scene (a built-in template; its test frames' cameras and objects as a seed-0 export draws them; at
``--res`` on its larger side, in the render's own aspect), every row is scored against a ``--reference-spp`` Cycles render of the same view, the scene's
materials and world untouched:
- ``eevee_default``: EEVEE as a new user has it (the scene's settings, refraction off);
- ``eevee_best``: EEVEE at its best (render.eevee_refraction_at_best), at ``--samples`` TAA samples;
- ``analytic_lookup``: the preview as it was, the bare refracted lookup, at the analytic prior's points
  (the weight-free default B; on bunny and buddha a trained B scores as the prior, bench/results/table1.md);
- ``analytic_shaded``: the same points with the preview's glass shading (ssnrb_addon/glass_shading.py), and
  EEVEE's own refraction (given the absorption it ignores) where the prior has no point, composited over EEVEE at
  its best (the button's image with *Compare with EEVEE* on);
- ``analytic_shaded_without_lights``: the same without the scene's lights seen in and through the glass
  (preview.scene_emitters): what they add;
- ``analytic_shaded_screen_space``: where the scene has glass objects small enough for the prior to trace inside
  their triangles (gems), the same without them: the screen-space prior alone;
- ``analytic_shaded_lit``: the same with *Compare with EEVEE* off, the button's default: where the prior has no
  point, the ray its path left the glass on followed through the scene probe (preview.render_scene_probe, its
  render in the seconds), else the prior's stand-in point looked up (blurred); the lit glass-free image outside the
  glass;
- ``oracle_shaded``: the preview's shading at the points tests/reference_tracer.py traces through the scene's own
  meshes (the glass objects' IOR, the scene's internal reflections), EEVEE's own refraction where the traced path
  has none: the ceiling of a better prior or B with this shading and this lit image (its seconds: the tracer's);
- ``ssnrb_shaded``: the button after a Bake: Preview Refraction (preview.run_preview, Compare with EEVEE off) with
  the run each of ``--seeds`` Bakes ships (bench gate's runs: the draft export, the Bake's training and gate; trained
  where missing, exported to ONNX as the Bake does), mean ± std over the seeds of each seed's mean over the frames;
  where the gate ships the prior it is ``analytic_shaded_lit`` through the button's own path;
- ``ssnrb_r``: the same Bakes with the neural renderer R inside the glass instead of the glass shading: R trained as
  ``train-renderer`` trains it (500 steps, on the Bake's export, the R-buffer of the run the Bake ships), fed the
  button's buffers (EEVEE's G-buffers and direct light, the albedo at the run's points) at the resolution it was
  trained at (its shading upsampled, guided by the G-buffers: ml/models/renderer.renderer_display_at), over the lit
  glass-free image outside the glass; torch in the bench (the ONNX R equals it, tests/test_onnx.py);
- ``eevee_equal_time``: EEVEE at its best at the TAA samples that take what ``analytic_shaded_lit`` takes;
- ``cycles_{n}spp`` / ``cycles_{n}spp_denoised``: Cycles at a few samples.
Columns: glass-only L1 of the display images, FLIP over the glass's bounding box, whole-image FLIP, and the
seconds of the row's renders and compute. Results: preview_quality[_RES].{json,md} and a side-by-side PNG per
scene (EEVEE at its best | SSNRB | Cycles reference | |error| maps). ``--rows ssnrb_shaded`` measures only that row
(with the reference, and ``analytic_shaded_lit`` beside it as the check) and merges it into the results there.
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

DEFAULT_SCENES = ("bunny", "buddha", "hemisphere", "tinted", "frosted")
CYCLES_LADDER = (1, 4, 16)
CHILD_MARK = "PREVIEW_QUALITY "


def _display(linear):
    from ..ml.image.display import display

    import torch

    return display(torch.from_numpy(np.ascontiguousarray(linear.transpose(2, 0, 1)))[None])[0].permute(1, 2, 0).numpy()


def _bounding_box(mask):
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def score(reference, image, glass) -> dict:
    """glass_l1, glass_flip (over the glass's bounding box) and whole-image flip of display images."""
    from ..ml.eval.image_metrics import flip

    a, b = _display(reference), _display(image)
    box = _bounding_box(glass)
    return {"glass_l1": float(np.abs(a - b)[glass].mean()), "glass_flip": flip(a[box], b[box]), "flip": flip(a, b)}


def _child(template: str, res: int, samples: int, reference_spp: int, figure: str, frames: str, runs: str = "",
           trained_only: str = "0", renderers: str = "") -> None:
    """In a fresh Blender module: build the template, then for each test frame (its camera and objects drawn
    as a seed-0 export draws them) render every row and print its scores as one marked line. ``runs``: the
    Bakes' run folders (comma-separated) for ``ssnrb_shaded``, ``renderers`` their R's for ``ssnrb_r``;
    ``trained_only`` "1": those rows alone (and the reference, and ``analytic_shaded_lit`` as the check)."""
    from ..ssnrb_addon.preview import preview_size
    from .. import ensure_registered
    from ..ssnrb_addon.scenes.builtin import template_with_roles

    ensure_registered()
    scene, roles, bounds = template_with_roles(template)
    size = preview_size(scene, res)
    from ..ssnrb_addon import apply_state
    from ..ssnrb_addon.sampling import sample_state

    for position, index in enumerate(int(i) for i in frames.split(",")):
        apply_state.apply_state(scene, roles, sample_state(roles.variation, 0, index))
        _frame_rows(scene, roles, bounds, size, samples, reference_spp,
                    figure if position == 0 else None, {"frame": index}, [r for r in runs.split(",") if r],
                    trained_only == "1", res, [r for r in renderers.split(",") if r])


def _trained_rows(scene, runs, res, samples, images, rows, renderers=()) -> None:
    """``ssnrb_shaded_seedK``: the button's image (Compare with EEVEE off) with each Bake's run, its wall seconds;
    ``ssnrb_r_seedK``: the same with R (``renderers[K]``) inside the glass, its seconds the preview's and R's."""
    from ..ssnrb_addon.preview import run_preview

    for seed, run in enumerate(runs):
        start = time.perf_counter()
        shown = run_preview(scene, run, to_images=False, resolution=res, samples=samples, compare=False)
        seconds = time.perf_counter() - start
        name = f"{SEED_ROW}{seed}"
        images[name] = shown.composite
        rows[name] = {"seconds": seconds}
        if seed < len(renderers):
            start = time.perf_counter()
            name = f"{RENDERER_SEED_ROW}{seed}"
            images[name] = renderer_composite(renderers[seed], shown)
            rows[name] = {"seconds": seconds + time.perf_counter() - start}


@functools.lru_cache(maxsize=None)
def _renderer(renderer_run: str):
    """(R of ``renderer_run``'s latest checkpoint, in eval mode; the export resolution it was trained at), loaded once
    per run in a bench process, however many frames it renders."""
    from ..formats.run_folder import list_checkpoints, read_checkpoint_config
    from ..ml.models.checkpoint import load_renderer

    checkpoint = list_checkpoints(renderer_run)[-1]
    return load_renderer(checkpoint).eval(), int(read_checkpoint_config(checkpoint)["dataset"]["resolution"])


def renderer_composite(renderer_run, shown) -> np.ndarray:
    """HxWx3 linear: R's image inside the glass of a preview (preview.PreviewResult), the lit glass-free image
    outside it. R sees what the button has: EEVEE's G-buffers and direct light, and its R-buffer texture is the
    albedo looked up at the run's refracted points (as train-renderer's R-buffer is the dataset's albedo looked up
    at the run's points). Its shading is computed at the resolution it was trained at and upsampled guided by the
    G-buffers (renderer_display_at at image_space/upsample.internal_factor: the preview's larger side over the
    export's resolution, the rule the preview's B follows)."""
    import torch

    from ..formats.frames import OPAQUE_INPUT_LAYOUT, layout_slice
    from ..image_space.upsample import internal_factor
    from ..ml.image.display import display_inverse
    from ..ml.models.renderer import renderer_display_at
    from ..ssnrb_addon.numpy_rbuffer import lookup

    model, trained_at = _renderer(str(renderer_run))
    inputs, glass = shown.inputs, shown.glass_mask
    albedo = inputs["opaque"][layout_slice(OPAQUE_INPUT_LAYOUT, "albedo")]
    rbuffer = lookup(albedo, shown.prediction["ndc"], glass)
    direct = np.stack([shown.gbuffer[f"direct.{c}"] for c in "rgb"]).astype(np.float32)
    factor = internal_factor(*glass.shape, trained_at)
    batch = {name: torch.from_numpy(np.ascontiguousarray(value, np.float32))[None] for name, value in (
        ("opaque", inputs["opaque"]), ("glass", inputs["glass"]), ("glass_mask", inputs["glass_mask"]),
        ("direct", direct), ("screen", albedo))}
    with torch.no_grad():
        display_image = renderer_display_at(model, batch, torch.from_numpy(rbuffer.astype(np.float32))[None], factor)
    radiance = display_inverse(display_image)[0].permute(1, 2, 0).numpy()
    return np.where(glass[..., None], radiance, shown.lit)


def _frame_rows(scene, roles, bounds, size, samples, reference_spp, figure, record, runs=(), trained_only=False,
                res=256, renderers=()) -> None:
    from ..ssnrb_addon.preview import render_cycles_reference, render_preview_frame

    rows, images = {}, {}

    start = time.perf_counter()
    reference = render_cycles_reference(scene, roles, size, reference_spp)
    reference_seconds = time.perf_counter() - start
    render_preview_frame(scene, roles, bounds, size, 1, False)  # warm: EEVEE compiles its shaders once
    start = time.perf_counter()
    compare = not trained_only or figure is not None  # EEVEE at its best: a row, or the figure's first panel
    frame = render_preview_frame(scene, roles, bounds, size, samples, compare)
    eevee_seconds = time.perf_counter() - start
    glass = frame.inputs["glass_mask"][0] > 0.5
    calls = frame.images["seconds"]
    if compare:
        images["eevee_best"] = frame.images["eevee"]
    prior = _AnalyticPoints.of(frame, bounds)
    if not trained_only:
        rows["eevee_best"] = {"seconds": calls["eevee"]}  # EEVEE's own render, alone
        _other_rows(scene, roles, bounds, size, samples, frame, prior, eevee_seconds, images, rows)
    _lit_row(frame, prior, bounds, roles, scene, images, rows)
    if not trained_only:
        # EEVEE at its best with its samples lowered (or raised) until its render takes what that preview takes
        equal = max(1, int(samples * rows["analytic_shaded_lit"]["seconds"] / max(calls["eevee"], 1e-6)))
        again = render_preview_frame(scene, roles, bounds, size, equal, True)
        images["eevee_equal_time"] = again.images["eevee"]
        rows["eevee_equal_time"] = {"seconds": again.images["seconds"]["eevee"], "samples": equal}
        for spp in CYCLES_LADDER:
            for denoise in (False, True):
                name = f"cycles_{spp}spp" + ("_denoised" if denoise else "")
                start = time.perf_counter()
                images[name] = render_cycles_reference(scene, roles, size, spp, denoise)
                rows[name] = {"seconds": time.perf_counter() - start}
    _trained_rows(scene, runs, res, samples, images, rows, renderers)
    for name, image in images.items():
        if name in rows:
            rows[name].update(score(reference, image, glass))

    if figure:
        from ..formats.png import write_png

        shown_row = f"{SEED_ROW}0" if f"{SEED_ROW}0" in images else DEFAULT_ROW
        shown = [images["eevee_best"], images[shown_row], reference]
        errors = [np.repeat(np.abs(_display(image) - _display(reference)).mean(-1, keepdims=True), 3, -1)
                  for image in (images["eevee_best"], images[shown_row])]
        write_png(figure, np.concatenate([_display(image) for image in shown]
                                         + [np.clip(4 * e, 0, 1) for e in errors], axis=1))
    print(CHILD_MARK + json.dumps({**record, "size": list(size), "glass_pixels": int(glass.sum()),
                                   "reference_seconds": reference_seconds, "rows": rows}), flush=True)


@dataclass
class _AnalyticPoints:
    """The weight-free B's points of one preview frame (the analytic prior), its stand-in and its seconds."""
    points: np.ndarray    # (3, H, W) world
    valid: np.ndarray     # (H, W): the prior has a point, in the glass
    stand_in: object      # preview.StandIn: what the preview looks up where the prior failed
    seconds: float

    @classmethod
    def of(cls, frame, bounds) -> "_AnalyticPoints":
        from ..image_space import analytic_prior
        from ..ssnrb_addon.preview import StandIn

        start = time.perf_counter()
        prior, stand_in = analytic_prior.prior_channels_and_stand_in(frame.inputs, bounds, leaving_rays=True)
        seconds = time.perf_counter() - start
        glass = frame.inputs["glass_mask"][0] > 0.5
        return cls(bounds.denormalise(prior[0][0:3]), (prior[0][5] > 0.5) & glass, StandIn.of(prior[0], stand_in[0]),
                   seconds)


def _lit_row(frame, prior, bounds, roles, scene, images, rows) -> None:
    """``analytic_shaded_lit``: Compare with EEVEE off, no weights: the lit glass-free image outside the glass,
    where the prior has no point the ray it left the glass on followed through the scene probe
    (preview.render_scene_probe; its render counted) or else its stand-in point looked up (blurred), no comparison
    render: the button's path."""
    from ..ssnrb_addon.preview import glass_optics, render_scene_probe, shade_composite, world_environment

    calls = frame.images["seconds"]
    start = time.perf_counter()
    probe = render_scene_probe(scene, roles, world_environment(scene))
    images["analytic_shaded_lit"], _ = shade_composite(frame, prior.points, prior.valid, glass_optics(roles),
                                                       probe, bounds, compare=False, stand_in=prior.stand_in)
    rows["analytic_shaded_lit"] = {"seconds": calls["data"] + calls["lit"] + prior.seconds
                                   + time.perf_counter() - start}


def _other_rows(scene, roles, bounds, size, samples, frame, prior, eevee_seconds, images, rows) -> None:
    """Every row but the reference, EEVEE at its best, the button's default and the trained ones."""
    import bpy

    from ..image_space import analytic_prior
    from ..ssnrb_addon.numpy_rbuffer import lookup, project_to_ndc
    from ..ssnrb_addon.preview import glass_optics, shade_composite, world_environment

    from ..ssnrb_addon import blender_compat

    import tempfile

    path = Path(tempfile.mkdtemp(prefix="ssnrb-quality-")) / "default.exr"
    scene.render.engine = blender_compat.EEVEE_ENGINE
    scene.eevee.taa_render_samples = samples
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = *size, 100
    scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(path)
    start = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    rows["eevee_default"] = {"seconds": time.perf_counter() - start}
    from ..formats.exr import read_exr

    channels = read_exr(path)
    prefix = next(k for k in channels if k.endswith(".R") and "Combined" in k).rsplit(".", 1)[0]
    images["eevee_default"] = np.stack([channels[f"{prefix}.{c}"] for c in "RGB"], axis=-1)
    path.unlink()

    lit = frame.images["lit"]
    glass = frame.inputs["glass_mask"][0] > 0.5
    points, valid, prior_seconds = prior.points, prior.valid, prior.seconds
    ndc, _ = project_to_ndc(points, frame.inputs["V"], frame.inputs["P"])
    images["analytic_lookup"] = np.where(valid[..., None], lookup(lit.transpose(2, 0, 1), ndc).transpose(1, 2, 0),
                                         frame.images["eevee"])
    rows["analytic_lookup"] = {"seconds": eevee_seconds + prior_seconds}  # all three calls: what the button does
    start = time.perf_counter()
    world = world_environment(scene)
    optics = glass_optics(roles)
    images["analytic_shaded"], _ = shade_composite(frame, points, valid, optics, world, bounds, compare=True)
    rows["analytic_shaded"] = {"seconds": eevee_seconds + prior_seconds + time.perf_counter() - start}
    start = time.perf_counter()  # what the lights seen in and through the glass add
    images["analytic_shaded_without_lights"], _ = shade_composite(replace(frame, lights=()), points, valid, optics,
                                                                  world, bounds, compare=True)
    rows["analytic_shaded_without_lights"] = {"seconds": eevee_seconds + prior_seconds + time.perf_counter() - start}
    if frame.inputs.get("glass_mesh") is not None:  # what tracing inside the glass objects' triangles buys
        start = time.perf_counter()
        screen_prior = analytic_prior.prior_channels({k: v for k, v in frame.inputs.items() if k != "glass_mesh"},
                                                     bounds)[0]
        screen_points, screen_valid = bounds.denormalise(screen_prior[0:3]), (screen_prior[5] > 0.5) & glass
        images["analytic_shaded_screen_space"], _ = shade_composite(frame, screen_points, screen_valid, optics,
                                                                    world, bounds, compare=True)
        rows["analytic_shaded_screen_space"] = {"seconds": eevee_seconds + time.perf_counter() - start}
    start = time.perf_counter()
    traced_points, traced_valid = _traced_oracle(scene, roles, frame)
    images["oracle_shaded"], _ = shade_composite(frame, traced_points, traced_valid & glass, optics, world, bounds,
                                                 compare=True)
    rows["oracle_shaded"] = {"seconds": time.perf_counter() - start}


def _traced_oracle(scene, roles, frame):
    """The refracted points of the preview's camera rays (pixel centres) traced by tests/reference_tracer.py through
    the scene's evaluated meshes: -> ((3, H, W) world, (H, W) valid)."""
    import bpy

    from ..formats.camera import camera_ray_directions
    from .workspace import tests_module

    tracer, meshes = tests_module("reference_tracer"), tests_module("blender_meshes")
    depsgraph = bpy.context.evaluated_depsgraph_get()

    def mesh_of(name):
        return meshes.world_mesh(bpy.data.objects[name].evaluated_get(depsgraph))

    glass = []
    for g in roles.glass:
        mesh, smooth, normals = mesh_of(g.name)
        glass.append((mesh, float(g.ior), smooth, normals))
    opaque = [mesh_of(name)[0] for name in roles.opaque if bpy.data.objects[name].type == "MESH"]
    height, width = frame.images["lit"].shape[:2]
    origin, directions = camera_ray_directions(np.array(frame.camera["view"]), np.array(frame.camera["projection"]),
                                               height, width)
    traced = tracer.trace_refraction(origin, directions, glass, opaque,
                                     tir_reflections=int(scene.ssnrb.tir_reflections))
    points = np.nan_to_num(traced["position"]).transpose(2, 0, 1).astype(np.float32)
    return points, np.asarray(traced["valid"], bool)


TEST_FRAMES = (9, 19)  # the first two test-split frames of a seed-0 export (formats/contract.split_of)
# what the button shows (Compare with EEVEE off, its default): after a Bake, the shipped run's preview; without
# one (or before the trained row is measured), a B on the analytic base that stays at its prior
DEFAULT_ROW, TRAINED_ROW, RENDERER_ROW = "analytic_shaded_lit", "ssnrb_shaded", "ssnrb_r"
SEED_ROW, RENDERER_SEED_ROW = TRAINED_ROW + "_seed", RENDERER_ROW + "_seed"
RENDERER_STEPS = 500  # train-renderer's budget in the benches (bench/results/table1.md)


def bake_runs(template: str, seeds: int, work_root) -> list[Path]:
    """The run folders ``seeds`` Bakes of ``template`` ship (bench gate's in the work folder ``work_root``; trained
    where missing), each exported to ONNX as the Bake does after training. A run the gate has shipped is finished
    (a Bake stopped by the stall rule too) and is not trained again: ``train --resume`` would go on from its
    last step."""
    from ..formats.run_folder import shipped_record
    from ..ml.deploy.onnx import export_onnx
    from .gate import bake_jobs
    from .workspace import Workspace

    work = Workspace(work_root)
    _, jobs = bake_jobs(work, template, range(seeds))
    work.train([job for job in jobs if shipped_record(job.out) is None])
    for job in jobs:
        export_onnx(job.out)
    return [job.out for job in jobs]


def renderer_runs(template: str, runs: list, work_root) -> list[Path]:
    """One R per Bake's run (``runs[K]``, seed K), trained as ``train-renderer`` trains it on the Bake's export with
    that run's R-buffer, in the work folder's runs/preview_r/TEMPLATE_seedK (trained where missing)."""
    from .gate import bake_jobs
    from .workspace import RendererJob, Workspace

    work = Workspace(work_root)
    dataset, _ = bake_jobs(work, template, range(len(runs)))
    jobs = [RendererJob(dataset, work.run_dir("preview_r", f"{template}_seed{seed}"), RENDERER_STEPS,
                        generator=Path(run), seed=seed) for seed, run in enumerate(runs)]
    work.train(jobs)
    return [job.out for job in jobs]


def _seed_rows(per_frame: list, prefix: str = SEED_ROW) -> tuple[dict, list]:
    """A trained row over seeds (each seed's mean over the frames, then mean ± std over the seeds) and each
    seed's means, from the frames' rows named ``prefix`` + K; those per-seed rows taken out of the frames' rows."""
    from .stats import mean_std

    seeds = sorted({name for e in per_frame for name in e["rows"] if name.startswith(prefix)},
                   key=lambda name: int(name[len(prefix):]))
    per_seed = [{metric: float(np.mean([e["rows"][name][metric] for e in per_frame]))
                 for metric in per_frame[0]["rows"][name]} for name in seeds]
    for e in per_frame:
        for name in seeds:
            e["rows"].pop(name)
    if not per_seed:
        return {}, []
    return {metric: mean_std([s[metric] for s in per_seed]) for metric in per_seed[0]}, per_seed


def run_bench(scenes=DEFAULT_SCENES, res: int = 256, samples: int = 16, reference_spp: int = 1024,
              frames=TEST_FRAMES, out="bench/results", progress=print, seeds: int = 0, work=None,
              trained_only: bool = False, with_renderer: bool = True) -> dict:
    """-> {res, samples, reference_spp, scenes: {name: {default, frames, rows: {row: {metric: mean_std}}}}}.
    ``seeds``: Bakes per scene for the trained rows (0: none); ``with_renderer``: ``ssnrb_r`` too."""
    from .stats import machine_facts, mean_std
    from .workspace import DEFAULT_WORK, child_lines

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)  # the Blender process writes the figures there
    suffix = "" if res == 256 else f"_{res}"
    result = {"res": res, "samples": samples, "reference_spp": reference_spp, "scenes": {}}
    for template in scenes:
        runs = bake_runs(template, seeds, work or DEFAULT_WORK) if seeds else []
        renderers = renderer_runs(template, runs, work or DEFAULT_WORK) if runs and with_renderer else []
        progress(f"preview-quality: {template} at {res} px, test frames {list(frames)}"
                 + (f", {len(runs)} Bakes' runs" if runs else ""))
        figure = out / f"preview_quality{suffix}_{template}.png"
        per_frame = [json.loads(line) for line in child_lines(
            __name__, [template, res, samples, reference_spp, str(figure), ",".join(map(str, frames)),
                       ",".join(map(str, runs)), int(trained_only), ",".join(map(str, renderers))], CHILD_MARK,
            f"bench preview-quality's Blender process for {template}")]
        for entry in per_frame:
            progress(f"  frame {entry['frame']}: " + ", ".join(f"{name} {row['glass_l1']:.4f}"
                                                               for name, row in entry["rows"].items()))
        trained, per_seed = _seed_rows(per_frame)
        with_r, r_per_seed = _seed_rows(per_frame, RENDERER_SEED_ROW)
        names = list(per_frame[0]["rows"])
        entry = result["scenes"][template] = {
            "default": TRAINED_ROW if trained else DEFAULT_ROW, "frames": [e["frame"] for e in per_frame],
            "size": per_frame[0]["size"], "glass_pixels": [e["glass_pixels"] for e in per_frame],
            "figure": figure.name,
            "rows": {name: {metric: mean_std([e["rows"][name][metric] for e in per_frame])
                            for metric in per_frame[0]["rows"][name]}
                     for name in names}}
        if trained:
            from ..formats.run_folder import shipped_record

            entry["rows"][TRAINED_ROW] = trained
            entry["seeds"] = [{"run": str(run), "shipped": (shipped_record(run) or {}).get("shipped"), **means}
                              for run, means in zip(runs, per_seed)]
        if with_r:
            entry["rows"][RENDERER_ROW] = with_r
            entry["renderer_seeds"] = [{"run": str(run), **means} for run, means in zip(renderers, r_per_seed)]
    result["machine"] = machine_facts()
    return result


def merge_rows(earlier: dict, measured: dict) -> dict:
    """``earlier`` results with the rows (and seeds, default, figure) ``measured`` holds replacing or joining
    theirs, scene by scene; a scene only ``measured`` has joins whole."""
    merged = json.loads(json.dumps(earlier))
    for name, entry in measured["scenes"].items():
        if name not in merged["scenes"]:
            merged["scenes"][name] = entry
            continue
        scene = merged["scenes"][name]
        scene["rows"].update(entry["rows"])
        for key in ("seeds", "renderer_seeds", "default", "figure"):
            if key in entry:
                scene[key] = entry[key]
    # the rows measured again, and where: their seconds are that machine's, the other rows' the first run's
    merged.setdefault("remeasured", []).append({"scenes": list(measured["scenes"]), "rows": sorted(
        {row for entry in measured["scenes"].values() for row in entry["rows"]}), "machine": measured["machine"]})
    return merged


def format_markdown(result: dict) -> str:
    from .stats import cell

    lines = [f"# Preview quality: the image the button shows against Cycles {result['reference_spp']} spp",
             "", f"Larger side {result['res']} px in each render's aspect, the scene's test frames (mean ± std over "
             f"frames), EEVEE at "
             f"{result['samples']} TAA samples, software GL, 2 cores. Display images (Reinhard + sRGB); glass FLIP "
             f"over the glass's bounding box. {TRAINED_ROW}: the button after a Bake (the run each seed's Bake ships, "
             "named after the row), mean ± std over the seeds of each seed's mean over the frames.", "",
             "| scene | row | glass L1 | glass FLIP | FLIP | seconds |", "|---|---|---|---|---|---|"]
    for scene, entry in result["scenes"].items():
        for name, row in entry["rows"].items():
            mark = " (**shown**)" if name == entry["default"] else ""
            if name == "eevee_equal_time":
                mark += f" (TAA {row['samples']['mean']:.0f})"
            if name == TRAINED_ROW and entry.get("seeds"):
                shipped = [s["shipped"] for s in entry["seeds"]]
                mark += f" ({len(shipped)} seeds; ships " + ", ".join(
                    f"{k} x{shipped.count(k)}" for k in sorted(set(shipped), key=str)) + ")"
            lines.append(f"| {scene} | {name}{mark} | {cell(row['glass_l1'])} | {cell(row['glass_flip'])} | "
                         f"{cell(row['flip'])} | {row['seconds']['mean']:.1f} |")
    for again in result.get("remeasured", []):
        machine = again["machine"]
        load = machine.get("load_average") or [float("nan")]
        when = f"Kept from an earlier run ({again['note']})" if again.get("note") else "Measured again later"
        lines += ["", f"{when}: {', '.join(again['rows'])} of {', '.join(again['scenes'])}, on "
                      f"{machine.get('platform')} ({machine.get('cpu_capability')}, load {load[0]:.2f}); compare "
                      "their seconds only with rows measured on the same machine."]
    return "\n".join(lines) + "\n"


def run(args) -> int:
    from ..errors import SsnrbError
    from .stats import write_results

    scenes = tuple(args.scenes) if getattr(args, "scenes", None) else DEFAULT_SCENES
    res = getattr(args, "res", None) or 256
    frames = tuple(range(9, 10 * (args.frames or len(TEST_FRAMES)), 10))
    rows = tuple(getattr(args, "rows", None) or ())
    if not set(rows) <= {TRAINED_ROW, RENDERER_ROW}:
        raise SsnrbError(f"bench preview-quality --rows: only {TRAINED_ROW} and {RENDERER_ROW} can be measured "
                         f"alone (got {' '.join(rows)})")
    name = "preview_quality" + ("" if res == 256 else f"_{res}")
    result = run_bench(scenes, res=res, samples=getattr(args, "samples", None) or 16, frames=frames, out=args.out,
                       seeds=getattr(args, "seeds", None) or 3, work=getattr(args, "work", None),
                       trained_only=bool(rows), with_renderer=not rows or RENDERER_ROW in rows)
    earlier = Path(args.out) / f"{name}.json"
    if rows and earlier.is_file():
        result = merge_rows(json.loads(earlier.read_text()), result)
    write_results(args.out, name, result, format_markdown(result))
    print(format_markdown(result))
    return 0


if __name__ == "__main__":
    import sys

    _child(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), *sys.argv[5:])
