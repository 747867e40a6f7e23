"""Preview: EEVEE G-buffers of the camera view -> trained B (ONNX) -> W2S -> lookup, composited.

B runs from the run folder's generator.onnx with onnxruntime, projection and lookup in
numpy (onnx_inference.py, numpy_rbuffer.py): Blender's Python needs no torch. A B trained
on the analytic base gets the analytic prior of the frame, computed in numpy
(numpy_analytic.py) and timed as its own stage, "prior".

The networks were trained on Cycles exports; the preview feeds them EEVEE buffers made
with the same instrumented materials, and only channels that agree between the two
engines (positions, normals, albedo, roughness, masks; measured in tests/test_eevee_agreement.py).
Direct light does not agree and is not a network input.

The refraction shown is a lookup of EEVEE's glass-free lit render at B's projected
points (what a real-time engine would sample), composited inside the glass over EEVEE at
its best: EEVEE's own ray-traced refraction on (render.eevee_refraction_at_best; image
*SSNRB EEVEE*), since without it EEVEE draws glass as an opaque dark surface. That render is
also the comparison, so where B has no usable prediction the preview shows EEVEE's refraction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..errors import SsnrbError
from . import apply_state, blender_compat, instrument, roles as roles_module
from .console_log import blender_output_kept_on_failure
from .render import FrameRenderer, RenderJob, world_is_uniform
from .scratch import Scratch

REFRACTION_IMAGE = "SSNRB Refraction"
EEVEE_IMAGE = "SSNRB EEVEE"
PREVIEW_IMAGE = "SSNRB Preview"
CYCLES_IMAGE = "SSNRB Cycles"


@dataclass
class PreviewResult:
    composite: np.ndarray            # HxWx3, row 0 at the top
    eevee: np.ndarray | None         # the comparison, EEVEE at its best (its own refraction on); None unless asked
    refraction: np.ndarray           # the reconstructed refraction (zero outside `mask`)
    mask: np.ndarray                 # glass pixels with a usable prediction
    glass_mask: np.ndarray
    milliseconds: dict = field(default_factory=dict)
    gbuffer: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    cycles: np.ndarray | None = None  # Cycles' render of the same view, when asked for
    inputs: dict = field(default_factory=dict)      # B's inputs (ml/dataset.generator_inputs' arrays)
    prediction: dict = field(default_factory=dict)  # onnx_inference.predict_rbuffer's R-buffer
    lit: np.ndarray | None = None    # EEVEE's lit glass-free image, where the refraction is looked up

    def timing_text(self) -> str:
        return "; ".join(f"{name} {ms:.1f} ms" for name, ms in self.milliseconds.items())


def _image_to_blender(name: str, rgb: np.ndarray, alpha: np.ndarray | None = None):
    height, width = rgb.shape[:2]
    image = bpy.data.images.get(name)
    if image is None or tuple(image.size) != (width, height):
        if image is not None:
            bpy.data.images.remove(image)
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    alpha = np.ones((height, width), np.float32) if alpha is None else alpha.astype(np.float32)
    rgba = np.concatenate([rgb.astype(np.float32), alpha[..., None]], axis=-1)[::-1]  # Blender's row 0 is the bottom
    image.pixels.foreach_set(rgba.reshape(-1))
    image.update()
    return image


def render_cycles_reference(scene, roles, resolution: int, spp: int) -> np.ndarray:
    """Cycles' path-traced image of the current camera view (the preview's ground truth)."""
    with Scratch() as scratch:
        instrument.instrument_objects(scratch, scene, roles, [0.0, 0.0, 0.0])
        instrument.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, roles, RenderJob(resolution, 1, spp, True, False), [0.0, 0.0, 0.0])
        renderer._apply(renderer.beauty_settings)
        scene.cycles.samples = spp
        raw = renderer._render(["beauty"], resolution, "cycles_reference")
    return np.stack([raw[f"beauty.Combined.{c}"] for c in "RGB"], axis=-1)


def preview_resolution(scene, asked: int = 0) -> int:
    """The preview's square side: ``asked``, else the scene's SSNRB preview setting, else its render size
    (the larger side times the percentage; the views B was trained on are square)."""
    setting = getattr(getattr(scene, "ssnrb", None), "preview_resolution", 0)
    if asked or setting:
        return int(asked or setting)
    render = scene.render
    return max(1, round(max(render.resolution_x, render.resolution_y) * render.resolution_percentage / 100))


def run_preview(scene, run_dir: str, to_images: bool = True, cycles_spp: int = 0, threads: int = 0,
                resolution: int = 0, compare: bool = True) -> PreviewResult:
    """threads: onnxruntime's threads for B (0 = all cores); resolution: see preview_resolution;
    compare: also render EEVEE at its best, which the refraction is then composited over (without it,
    over the lit glass-free image: no glass shadows, and the bare background where B has no prediction).

    The network stays loaded between previews (onnx_inference keeps its session while the file is
    unchanged); EEVEE keeps its compiled shaders. Every buffer depends on the view, so each preview
    renders them all (render.FrameRenderer.render_preview).
    """
    from ..formats.frames import CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY, SceneBounds, generator_inputs, \
        load_object_textures
    from .onnx_inference import needs_prior, open_run_generator, predict_rbuffer, prior_of

    milliseconds = {}
    start = time.perf_counter()
    network = open_run_generator(run_dir, threads)  # a missing, foreign or stale .onnx fails here, before rendering
    config = network.config
    roles = roles_module.gather_roles(scene)
    dataset = config.get("dataset", {})
    scene_glass = [g.stable_id for g in roles.glass]
    if dataset.get("glass") and dataset["glass"] != scene_glass:
        raise SsnrbError(f"run {run_dir} was trained on glass {dataset['glass']} but this scene has {scene_glass}: "
                         f"bake this scene, or open the scene the run was trained on")
    bounds = network.bounds or SceneBounds(tuple(dataset["bounds"]["min"]), tuple(dataset["bounds"]["max"]))
    resolution = preview_resolution(scene, resolution)
    object_textures = None
    if network.method in ("uv", "hybrid"):  # ml/models.TEXTURE_METHODS
        from ..formats import contract

        path = Path(dataset.get("path", ""))
        if not (path / contract.MANIFEST_NAME).is_file():
            raise SsnrbError(f"a {network.method} run looks up the opaque objects' textures of the dataset it "
                             f"was trained on, {path}, which is not there any more; put the dataset back there "
                             f"or retrain on its new location")
        object_textures = load_object_textures(path, contract.read_manifest(path))
    milliseconds["load"] = (time.perf_counter() - start) * 1e3

    uniform_world = world_is_uniform(scene.world)  # before instrument_world replaces it
    with blender_output_kept_on_failure("preview G-buffers"), Scratch() as scratch:
        instrument.instrument_objects(scratch, scene, roles, [1.0 - v for v in bounds.low])
        instrument.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, roles, RenderJob(resolution, 1, 1, False, False,
                                                                   engine=blender_compat.EEVEE_ENGINE), [0.0, 0.0, 0.0])
        bpy.context.view_layer.update()
        camera = apply_state.camera_record(scene, roles.camera, resolution)
        start = time.perf_counter()
        gbuffer, images = renderer.render_preview(compare, uniform_world)
        milliseconds["eevee"] = (time.perf_counter() - start) * 1e3

    frame = {**gbuffer, CAMERA_VIEW_KEY: np.array(camera["view"]),
             CAMERA_PROJECTION_KEY: np.array(camera["projection"])}
    inputs = generator_inputs(frame, len(roles.glass), bounds)
    prior = None
    if needs_prior(network):  # a B on the analytic base: the image-space prior, in numpy (numpy_analytic.py)
        start = time.perf_counter()
        prior = prior_of(network, inputs)
        milliseconds["prior"] = (time.perf_counter() - start) * 1e3
    start = time.perf_counter()
    # Looked up in EEVEE's lit glass-free image (hybrid: the object textures where the point is hidden;
    # uv: the object textures, albedo only), so the R-buffer's texture is the refraction shown.
    predicted = predict_rbuffer(network, inputs, object_textures, prior, screen=images["lit"].transpose(2, 0, 1))
    milliseconds["B + projection + lookup"] = (time.perf_counter() - start) * 1e3

    start = time.perf_counter()
    mask = predicted["valid"][0].astype(bool)
    refraction = np.where(mask[..., None], predicted["rbuffer_texture"].transpose(1, 2, 0), 0.0)
    composite = np.where(mask[..., None], refraction, images["eevee"] if compare else images["lit"])
    milliseconds["composite"] = (time.perf_counter() - start) * 1e3
    result = PreviewResult(composite=composite, eevee=images["eevee"], refraction=refraction, mask=mask,
                           glass_mask=inputs["glass_mask"][0] > 0.5, milliseconds=milliseconds,
                           gbuffer=gbuffer, camera=camera, inputs=inputs, prediction=predicted, lit=images["lit"])
    if cycles_spp:
        start = time.perf_counter()
        with blender_output_kept_on_failure("preview's Cycles reference"):
            result.cycles = render_cycles_reference(scene, roles, resolution, cycles_spp)
        milliseconds[f"cycles {cycles_spp} spp"] = (time.perf_counter() - start) * 1e3
    if to_images:
        from .preview_compositor import build_compositor

        refraction_image = _image_to_blender(REFRACTION_IMAGE, refraction, mask)
        _image_to_blender(PREVIEW_IMAGE, composite)
        if result.eevee is not None:
            _image_to_blender(EEVEE_IMAGE, result.eevee)
        cycles_image = _image_to_blender(CYCLES_IMAGE, result.cycles) if result.cycles is not None else None
        build_compositor(scene, refraction_image, cycles_image)
    return result
