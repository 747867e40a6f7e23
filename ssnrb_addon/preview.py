"""Preview: EEVEE G-buffers of the camera view -> trained B (ONNX) -> W2S -> lookup, composited.

B runs from the run folder's generator.onnx with onnxruntime, projection and lookup in
numpy (onnx_inference.py, numpy_rbuffer.py): Blender's Python needs no torch. A B trained
on the analytic base gets the analytic prior of the frame, computed in numpy by the code
training used (image_space/analytic_prior.py) and timed as its own stage, "prior". B itself runs at the
resolution it was trained at, its offset from the prior upsampled to the preview's (image_space/upsample.py).

The networks were trained on Cycles exports; the preview feeds them EEVEE buffers made
with the same instrumented materials, and only channels that agree between the two
engines (positions, normals, albedo, roughness, masks; measured in tests/test_eevee_agreement.py).
Direct light does not agree and is not a network input.

Inside the glass the preview shades what B points at as glass (glass_shading.py, DESIGN.md §8):
Fresnel between a reflection and the refracted lookup of EEVEE's glass-free lit render (what a
real-time engine would sample), tinted and absorbed as the material says and blurred by its
roughness. Outside the glass, and where B has no usable prediction, it shows EEVEE at its best:
EEVEE's own ray-traced refraction on (render.eevee_refraction_at_best; image *SSNRB EEVEE*), since
without it EEVEE draws glass as an opaque dark surface. That render is also the comparison; without it
(*Compare with EEVEE* off, several times faster) the lit glass-free image is the background and the prior's
stand-in point is looked up where B has none, blurred by why the prior gave up (StandIn). Every image keeps
the render's own aspect and the world as the scene has it.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..errors import SsnrbError
from . import apply_state, blender_compat, render_modes, roles as roles_module
from .console_log import blender_output_kept_on_failure
from .render import FrameRenderer, RenderJob, world_is_uniform
from .scratch import Scratch

REFRACTION_IMAGE = "SSNRB Refraction"
EEVEE_IMAGE = "SSNRB EEVEE"
PREVIEW_IMAGE = "SSNRB Preview"
CYCLES_IMAGE = "SSNRB Cycles"
# glass pixels from which shade_glass computes the refracted lookup and the mirrored rays on two threads
PARALLEL_SHADING_PIXELS = 1 << 16


@dataclass
class PreviewResult:
    composite: np.ndarray            # HxWx3, row 0 at the top
    eevee: np.ndarray | None         # the comparison, EEVEE at its best (its own refraction on); None unless asked
    refraction: np.ndarray           # the reconstructed refraction (zero outside `mask`)
    mask: np.ndarray                 # glass pixels the preview replaces (glass shading: all; lookup: B's valid ones)
    glass_mask: np.ndarray
    milliseconds: dict = field(default_factory=dict)
    gbuffer: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    cycles: np.ndarray | None = None  # Cycles' render of the same view, when asked for
    inputs: dict = field(default_factory=dict)      # B's inputs (formats/frames.generator_inputs' arrays)
    prediction: dict = field(default_factory=dict)  # onnx_inference.predict_rbuffer's R-buffer
    lit: np.ndarray | None = None    # EEVEE's lit glass-free image, where the refraction is looked up
    samples: int = 0                 # EEVEE's TAA samples of the lit image and the comparison
    world: object = None             # glass_shading.WorldMap or SceneProbe: what a ray leaving the screen sees

    def timing_text(self) -> str:
        factor = self.prediction.get("factor", 1)
        return "; ".join(f"{name} {ms:.1f} ms" for name, ms in self.milliseconds.items()) + (
            f" (B at 1/{factor} resolution)" if factor > 1 else "")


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


def render_cycles_reference(scene, roles, size: tuple[int, int], spp: int, denoise: bool = False) -> np.ndarray:
    """Cycles' path-traced image of the current camera view at ``size`` (width, height): the preview's
    ground truth, the scene's own materials and world."""
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, roles, [0.0, 0.0, 0.0])
        render_modes.instrument_world(scratch, scene)
        job = RenderJob(size[0], 1, spp, True, denoise, height=size[1])
        renderer = FrameRenderer(scratch, scene, roles, job, [0.0, 0.0, 0.0])
        raw = renderer.render_beauty(spp, denoise, 0, "cycles_reference")
    return np.stack([raw[f"cycles_reference.{c}"] for c in "rgb"], axis=-1)


def preview_size(scene, asked: int = 0) -> tuple[int, int]:
    """The preview's (width, height): the scene's render size times its percentage, in the render's own
    aspect; ``asked`` or the scene's SSNRB Preview Size, when set, is the larger side."""
    render = scene.render
    width = max(1, round(render.resolution_x * render.resolution_percentage / 100))
    height = max(1, round(render.resolution_y * render.resolution_percentage / 100))
    side = int(asked or getattr(getattr(scene, "ssnrb", None), "preview_resolution", 0))
    if side:
        scale = side / max(width, height)
        width, height = max(1, round(width * scale)), max(1, round(height * scale))
    return width, height


def preview_samples(scene, asked: int = 0) -> int:
    """EEVEE's TAA samples for the lit image and the comparison: ``asked``, else the scene's SSNRB Preview
    Samples, else the scene's own EEVEE render samples."""
    setting = getattr(getattr(scene, "ssnrb", None), "preview_samples", 0)
    return int(asked or setting or scene.eevee.taa_render_samples)


WORLD_MAP_WIDTH, WORLD_MAP_SAMPLES = 64, 16


def _uniform_world_colour(world) -> np.ndarray:
    if world.node_tree is None:
        return np.asarray(world.color[:3], np.float32)
    outputs = [n for n in world.node_tree.nodes if n.type == "OUTPUT_WORLD"]
    active = ([n for n in outputs if n.is_active_output] or outputs or [None])[0]
    if active is None or not active.inputs["Surface"].is_linked:
        return np.zeros(3, np.float32)
    node = active.inputs["Surface"].links[0].from_node
    return np.asarray(node.inputs["Color"].default_value[:3], np.float32) * np.float32(
        node.inputs["Strength"].default_value)


_WORLD_MAPS: dict = {}  # world signature -> its map: a second preview of the same world renders none


def _world_signature(world, width: int, samples: int) -> str:
    """Every node's type, input values, colour ramp and image, and every link of the world's tree: what its map
    depends on."""
    def value(socket):
        default = getattr(socket, "default_value", None)
        return repr(tuple(default) if hasattr(default, "__len__") and not isinstance(default, str) else default)

    nodes = []
    for node in world.node_tree.nodes:
        ramp = getattr(node, "color_ramp", None)
        image = getattr(node, "image", None)
        nodes.append((node.name, node.bl_idname, [(i.identifier, value(i)) for i in node.inputs],
                      [(e.position, tuple(e.color)) for e in ramp.elements] if ramp else None,
                      image.filepath if image else None))
    links = [(link.from_node.name, link.from_socket.identifier, link.to_node.name, link.to_socket.identifier)
             for link in world.node_tree.links]
    return json.dumps([world.name, width, samples, nodes, links], default=str)


def world_environment(scene, width: int = WORLD_MAP_WIDTH, samples: int = WORLD_MAP_SAMPLES):
    """The world's radiance by direction (glass_shading.WorldMap), what a ray leaving the screen sees: a uniform
    world's colour, any other world rendered by Cycles into a small equirectangular map (every object hidden),
    kept while the world's nodes stay as they are."""
    from .glass_shading import WorldMap

    world = scene.world
    if world is None:
        return WorldMap(colour=(0.0, 0.0, 0.0))
    if world_is_uniform(world):
        return WorldMap(colour=_uniform_world_colour(world))
    signature = _world_signature(world, width, samples)
    if signature not in _WORLD_MAPS:
        _WORLD_MAPS.clear()
        _WORLD_MAPS[signature] = _render_world_map(scene, width, samples)
    return _WORLD_MAPS[signature]


def _render_world_map(scene, width: int, samples: int):
    from .glass_shading import WorldMap

    channels = _render_equirectangular(scene, (0.0, 0.0, 0.0), width, samples, hidden=list(scene.objects))
    return WorldMap(image=_pass(channels, "Combined", "RGB"))


PROBE_WIDTH = 256    # the scene probe's equirectangular width (its height is half)
PROBE_SAMPLES = 4    # Cycles samples per probe texel, denoised


def render_scene_probe(scene, roles, world, width: int = PROBE_WIDTH, samples: int = PROBE_SAMPLES):
    """glass_shading.SceneProbe of the scene as it is now: Cycles' equirectangular view from the centre of the glass
    objects' box with the glass hidden, denoised, and each texel's distance from there (its Position pass; inf where
    the world shows); ``world`` (a WorldMap) is what a ray sees past every surface."""
    from mathutils import Vector

    from .glass_shading import SceneProbe

    glass = [scene.objects[g.name] for g in roles.glass]
    depsgraph = bpy.context.evaluated_depsgraph_get()
    corners = np.concatenate([np.array([obj.matrix_world @ Vector(c) for c in obj.bound_box])
                              for obj in (g.evaluated_get(depsgraph) for g in glass)])
    centre = (corners.min(axis=0) + corners.max(axis=0)) / 2
    channels = _render_equirectangular(scene, centre, width, samples, hidden=glass, positions=True, denoise=True)
    position = _pass(channels, "Position", "XYZ")
    distance = np.linalg.norm(position - centre, axis=-1).astype(np.float32)
    distance[~np.any(position != 0, axis=-1)] = np.inf  # Cycles writes no position where the world shows
    return SceneProbe(_pass(channels, "Combined", "RGB"), distance, centre, world)


def _pass(channels: dict, name: str, components: str) -> np.ndarray:
    """An EXR's pass ``name`` (any view layer prefix; a plain EXR's bare R, G, B), (H, W, len(components))."""
    def channel(c):
        ending = [k for k in channels if k.rsplit(".", 1)[-1] == c]
        named = [k for k in ending if k.count(".") >= 1 and k.rsplit(".", 2)[-2] == name]
        return channels[(named or ending)[0]]
    return np.stack([channel(c) for c in components], axis=-1)


def _render_equirectangular(scene, location, width: int, samples: int, hidden, positions: bool = False,
                            denoise: bool = False) -> dict:
    """Cycles' equirectangular view from ``location`` (glass_shading.WorldMap's convention), ``hidden`` objects left
    out of it, the scene restored after: its EXR channels (Combined, and Position with ``positions``)."""
    import math
    import tempfile

    from ..formats.exr import read_exr

    with Scratch() as scratch, tempfile.TemporaryDirectory(prefix="ssnrb-equirect-") as folder:
        data = bpy.data.cameras.new("ssnrb_equirect")
        scratch.on_exit(lambda: bpy.data.cameras.remove(data))
        data.type, data.panorama_type, data.clip_start = "PANO", "EQUIRECTANGULAR", 1e-4
        camera = bpy.data.objects.new("ssnrb_equirect", data)
        scene.collection.objects.link(camera)
        scratch.on_exit(lambda: bpy.data.objects.remove(camera))
        camera.location = tuple(float(v) for v in location)
        camera.rotation_euler = (math.pi / 2, 0.0, -math.pi / 2)  # longitude pi at the left edge, z up
        scratch.set(scene, "camera", camera)
        for obj in hidden:
            scratch.set(obj, "hide_render", True)
        for layer in scene.view_layers[1:]:
            scratch.set(layer, "use", False)
        if positions:
            scratch.set(scene.view_layers[0], "use_pass_position", True)
        render = scene.render
        for owner, name, value in ((render, "engine", "CYCLES"), (render, "resolution_x", width),
                                   (render, "resolution_y", width // 2), (render, "resolution_percentage", 100),
                                   (render, "film_transparent", False), (render, "use_compositing", False),
                                   (render, "use_sequencer", False), (scene.cycles, "samples", samples),
                                   (scene.cycles, "use_denoising", denoise),
                                   (scene.cycles, "use_adaptive_sampling", False)):
            scratch.set(owner, name, value)
        (blender_compat.set_multilayer_exr if positions else blender_compat.set_single_layer_exr)(
            scratch.set, render.image_settings)
        scratch.set(render.image_settings, "color_depth", "32")
        path = Path(folder) / "equirect.exr"
        scratch.set(render, "filepath", str(path))
        bpy.ops.render.render(write_still=True, scene=scene.name)
        return read_exr(path)


def glass_optics(roles) -> list:
    """The shading's per-slot optics from the scene's glass (roles.GlassObject)."""
    from .glass_shading import GlassOptics

    return [GlassOptics(ior=g.ior, colour=tuple(getattr(g, "colour", (1.0, 1.0, 1.0))),
                        roughness=float(getattr(g, "roughness", 0.0)),
                        absorption=tuple(getattr(g, "absorption", (0.0, 0.0, 0.0)))) for g in roles.glass]


def shade_glass(gbuffer: dict, inputs: dict, camera: dict, points, lit: np.ndarray, optics: list, world, bounds,
                escaped=None, fresnel: bool = True, transmittance: bool = True, back_fresnel: bool = False,
                escaped_directions=None, lights=(), blur_floor=None, reflection_factor: int | None = None,
                tables=None, escaped_origins=None, lookup_image=None) -> dict:
    """The glass term of the composite (glass_shading.py) around the refracted points ``points`` (3,H,W world,
    B's or a traced oracle's); ``world``: what a ray that leaves the screen sees (glass_shading.WorldMap, or
    glass_shading.SceneProbe, which follows the ray through the scene around the glass); ``escaped`` (HxW bool):
    glass pixels whose refracted ray has no point on screen and is followed there (from the G-buffer's two
    interfaces, or ``escaped_directions`` and ``escaped_origins`` HxWx3 where a tracer knows them: the ray that
    left the glass); ``blur_floor`` (HxW pixels): the
    least blur of each pixel's refracted lookup (a stand-in's: StandIn); ``reflection_factor``: the mirrored rays are
    traced on every factor-th pixel and their colour upsampled (glass_shading.upsampled_reflection; None:
    glass_shading.reflection_factor of the image); ``lights``: the scene's
    emitters (scene_emitters), which a smooth glass shows where its refracted ray (from the exit towards its
    point) or its mirrored ray meets one first: neither image has them (EEVEE draws no light as a surface);
    ``tables``: the frame's analytic_prior.FrameTables where the prior has built them (the mirrored rays reuse them);
    ``lookup_image``: the lit image the refraction is read in where it is rendered larger than ``lit`` (a multiple
    of its size: render.lit_supersampling), the blur scaled with it.
    -> {'glass' HxWx3 (zero off the glass), 'surface', 'refraction', 'reflection'}."""
    from . import glass_shading as gs
    from ..image_space.analytic_prior import opaque_marcher
    from .numpy_rbuffer import camera_depth, project_to_ndc

    height, width = lit.shape[:2]
    eye = np.linalg.inv(np.asarray(camera["view"], np.float64))[:3, 3]
    surface = gs.glass_surface(gbuffer, eye, optics)
    covered = surface.mask
    # the refracted lookup, read on the glass pixels only (zero elsewhere, where the composite shows no glass)
    points = np.asarray(points, np.float32)[:, covered][:, :, None]  # (3, M, 1)
    ndc, _ = project_to_ndc(points, inputs["V"], inputs["P"])
    exits = surface.at("exit")  # the glass pixels' values, in covered's order
    towards = points[:, :, 0].T - exits  # the refracted ray after the glass, to its point
    exit_to_hit = np.linalg.norm(towards, axis=-1)
    sigma = gs.blur_sigma_pixels(surface.at("roughness"), exit_to_hit, camera_depth(points, inputs["V"])[0, :, 0],
                                 height, inputs["P"])
    if blur_floor is not None:
        sigma = np.maximum(sigma, np.asarray(blur_floor, np.float32)[covered])
    smooth = np.ones(covered.shape, bool)  # no glass: roughness 0
    smooth.reshape(-1)[surface.pixels] = surface.at("roughness") <= gs.LIGHT_ROUGHNESS_LIMIT

    def with_lights(values, where, origins, directions, reach, seen_by):
        """``values`` (M, 3) of the ``where`` pixels, a light's radiance where their smooth glass's ray meets one."""
        if not lights:
            return values
        seen, radiance = gs.emitter_hits(lights, origins, directions, reach, seen_by)
        return np.where((seen & smooth[where])[:, None], radiance, values)

    def refracted():
        refraction = np.zeros(lit.shape, np.float32)
        source = lit if lookup_image is None else np.asarray(lookup_image, np.float32)
        scale = source.shape[0] / height  # the lookup image's pixels per the G-buffer's
        sx, sy = gs.ndc_to_texel(ndc[:, :, 0], source.shape[1], source.shape[0])
        refraction[covered] = with_lights(gs.BlurPyramid(source, float(scale * sigma.max(initial=0.0)))
                                          .read(sx, sy, scale * sigma),
                                          covered, exits, towards / np.maximum(exit_to_hit, 1e-12)[:, None],
                                          exit_to_hit, "transmission")
        if escaped is not None and np.any(escaped):
            leaving = (gs.exit_directions(surface, surface.back_normal) if escaped_directions is None
                       else np.asarray(escaped_directions, np.float32))[escaped]
            origins = surface.exit[escaped] if escaped_origins is None \
                else np.asarray(escaped_origins, np.float32)[escaped]
            refraction[escaped] = with_lights(world.along(origins, leaving), escaped, origins, leaving,
                                              np.full(int(escaped.sum()), np.inf), "transmission")
        return refraction

    def reflected():
        """The mirrored ray's first opaque hit on screen, else the world along it."""
        reflection = np.zeros(lit.shape, np.float32)
        if not covered.any():
            return reflection
        scale = float(np.linalg.norm(np.subtract(bounds.high, bounds.low)))
        march_to_opaque = opaque_marcher(inputs, bounds, tables=tables)  # tables built once for every ray

        # every glass pixel's mirrored ray, made once; ray_of: a pixel's row in them
        mirrored = gs.reflected_directions(surface, on_glass=True)
        starts = surface.at("position") + mirrored * np.float32(1e-3 * scale)
        ray_of = np.full(covered.shape, -1, np.int64)
        ray_of[covered] = np.arange(len(mirrored))

        def reflected_at(pixels):
            """The ``pixels``' (HxW bool, covered) mirrored rays: their first opaque hit on screen, else the world
            along them, and how far the hit is (REFLECTION_REACH_CAP x the scene where none) -> (their count, 4)."""
            origins, directions = starts[ray_of[pixels]], mirrored[ray_of[pixels]]
            hit, position = march_to_opaque(origins, directions)
            hit_ndc, on_screen = project_to_ndc(position.T[:, :, None], inputs["V"], inputs["P"])
            rx, ry = gs.ndc_to_texel(hit_ndc[:, :, 0], width, height)
            shown = hit & on_screen[0, :, 0]
            seen = np.empty((len(origins), 3), np.float32)
            seen[shown] = gs.bilinear(lit, rx[shown], ry[shown])
            seen[~shown] = world.along(origins[~shown], directions[~shown])
            reach = np.where(hit, np.linalg.norm(position - origins, axis=-1),
                             np.float32(gs.REFLECTION_REACH_CAP * scale))
            return np.concatenate([seen, reach[:, None]], axis=1)

        factor = gs.reflection_factor(height, width) if reflection_factor is None else reflection_factor
        if factor == 1:
            traced = reflected_at(covered)
        else:  # the lights below stay at every pixel: a highlight is smaller than the mirrored rays' spacing
            traced = gs.upsampled_reflection(reflected_at, covered, inputs["glass"], factor)[covered]
        reflection[covered] = with_lights(traced[:, :3], covered, starts, mirrored, traced[:, 3],  # nearer than
                                          "glossy")                                                # the opaque hit
        return reflection

    if int(covered.sum()) >= PARALLEL_SHADING_PIXELS:  # numpy lets go of the GIL in its loops: one half a core
        with ThreadPoolExecutor(max_workers=2) as pool:
            halves = pool.submit(refracted), pool.submit(reflected)
            refraction, reflection = (half.result() for half in halves)
    else:
        refraction, reflection = refracted(), reflected()
    glass = gs.composite_glass(surface, refraction, reflection, fresnel=fresnel, transmittance=transmittance,
                               back_fresnel=back_fresnel)
    return {"glass": glass, "surface": surface, "refraction": refraction, "reflection": reflection}


@dataclass(frozen=True)
class StandIn:
    """What the preview looks up where the prior gave up on a glass pixel: the point its ray was traced to (where it
    left the screen, where it first passed behind an opaque surface, its exit under total internal reflection),
    blurred by why it gave up (glass_shading.STAND_IN_SIGMA)."""

    points: np.ndarray  # (3, H, W) world (analytic_prior.prior_channels_and_stand_in)
    sigma: np.ndarray   # (H, W) pixels: its lookup's least blur
    origins: np.ndarray | None = None     # (3, H, W) world: the ray the path left the glass on, where it did
    directions: np.ndarray | None = None  # (3, H, W) unit; zero where it did not leave the glass

    @property
    def left_glass(self) -> np.ndarray:
        """(H, W): the pixels whose path left the glass on a ray (which a SceneProbe can follow)."""
        return np.any(self.directions != 0, axis=0)

    @classmethod
    def of(cls, prior: np.ndarray, stand_in: np.ndarray) -> "StandIn":
        """From one frame's prior channels (PRIOR_CHANNELS, H, W) and stand-in points (3, H, W), or points and
        leaving rays (9, H, W: prior_channels_and_stand_in's with ``leaving_rays``)."""
        from ..formats.frames import layout_slice
        from ..formats.refraction_prior import PRIOR_LAYOUT
        from .glass_shading import STAND_IN_SIGMA

        height = prior.shape[-2]
        sigma = np.zeros(prior.shape[-2:], np.float32)
        for reason, share in STAND_IN_SIGMA.items():
            sigma[prior[layout_slice(PRIOR_LAYOUT, reason)][0] > 0.5] = share * height
        stand_in = np.asarray(stand_in, np.float32)
        if len(stand_in) == 9:
            return cls(stand_in[0:3], sigma, stand_in[3:6], stand_in[6:9])
        return cls(stand_in, sigma)


def shade_composite(frame: "PreviewFrame", points, has_point, optics: list, world, bounds, compare: bool,
                    stand_in: StandIn | None = None, refraction_kept=None, reflection_factor: int | None = None,
                    tables=None) -> tuple[np.ndarray, dict]:
    """The button's image with glass shading, from refracted ``points`` (3,H,W world) usable where ``has_point``
    (HxW bool). Where a glass pixel has no point: with the comparison (``compare``) EEVEE's own refraction given
    the absorption it ignores, without it the shaded lookup at ``stand_in``, blurred (bench/results/
    design_choices.md), else the world along the exit direction. Outside the glass EEVEE at its
    best, or the lit glass-free image. ``refraction_kept`` (HxW bool, HxWx3): pixels whose refraction is given,
    unblurred (hybrid's object-texture fallback); ``tables``: shade_glass's. -> (composite HxWx3, shade_glass's
    dict)."""
    from .glass_shading import SceneProbe, composite_glass

    glass_mask = frame.inputs["glass_mask"][0] > 0.5
    missing = glass_mask & ~has_point
    escaped = blur_floor = origins = directions = None
    if not compare and stand_in is not None:
        points = np.where(missing[None], stand_in.points, points)
        blur_floor = np.where(missing, stand_in.sigma, np.float32(0.0))
        if isinstance(world, SceneProbe) and stand_in.directions is not None:  # followed past the screen
            escaped = missing & stand_in.left_glass
            origins, directions = stand_in.origins.transpose(1, 2, 0), stand_in.directions.transpose(1, 2, 0)
    elif not compare:
        escaped = missing
    shaded = shade_glass(frame.gbuffer, frame.inputs, frame.camera, points, frame.images["lit"], optics, world,
                         bounds, escaped=escaped, lights=frame.lights, blur_floor=blur_floor,
                         reflection_factor=reflection_factor, tables=tables, escaped_origins=origins,
                         escaped_directions=directions, lookup_image=frame.images.get("lookup"))
    glass = shaded["glass"]
    if refraction_kept is not None:
        keep, refraction = refraction_kept
        glass = composite_glass(shaded["surface"], np.where(keep[..., None], refraction, shaded["refraction"]),
                                shaded["reflection"])
    if compare:
        glass = np.where(has_point[..., None], glass, frame.images["eevee"] * shaded["surface"].absorbed)
    composite = np.where(glass_mask[..., None], glass, frame.images["eevee"] if compare else frame.images["lit"])
    return composite, {**shaded, "glass": np.where(glass_mask[..., None], glass, 0.0)}


@dataclass
class PreviewFrame:
    """EEVEE's buffers of the camera view, as the preview renders them (render.FrameRenderer.render_preview)."""

    gbuffer: dict      # decoded channels (render.FrameRenderer.decode's names)
    images: dict       # 'lit' (glass-free, lit), 'direct', 'eevee' (EEVEE at its best, or None): HxWx3; 'lookup':
    #                    the lit image at 2x2 pixels, or None
    camera: dict       # apply_state.camera_record
    inputs: dict       # B's inputs (formats/frames.generator_inputs)
    milliseconds: float
    lights: tuple = ()  # the scene's emitters at this frame (scene_emitters)


def render_preview_frame(scene, roles, bounds, size: tuple[int, int], samples: int, compare: bool) -> PreviewFrame:
    """The preview's EEVEE renders of the current camera view at ``size`` (width, height), instrumented and
    restored, and B's inputs from them."""
    from ..formats.frames import CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY, GLASS_MESH_KEY, generator_inputs
    from .glass_mesh import glass_mesh_array

    uniform_world = world_is_uniform(scene.world)  # before instrument_world replaces it
    with blender_output_kept_on_failure("preview G-buffers"), Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, roles, [1.0 - v for v in bounds.low])
        render_modes.instrument_world(scratch, scene)
        # the glass layers as depth peels: at 1920x1080 a layer per object would be 2 Mpx x 14 floats each
        job = RenderJob(size[0], 1, 1, False, False, engine=blender_compat.EEVEE_ENGINE, height=size[1],
                        glass_peels=True)
        renderer = FrameRenderer(scratch, scene, roles, job, [0.0, 0.0, 0.0])
        bpy.context.view_layer.update()
        camera = apply_state.camera_record(scene, roles.camera, size[0], size[1])
        start = time.perf_counter()
        gbuffer, images = renderer.render_preview(compare, uniform_world, samples)
        milliseconds = (time.perf_counter() - start) * 1e3
    frame = {**gbuffer, CAMERA_VIEW_KEY: np.array(camera["view"]),
             CAMERA_PROJECTION_KEY: np.array(camera["projection"])}
    # the prior traces inside the small glass objects (gems) on their triangles
    mesh = glass_mesh_array(scene, roles, renderer.glass_triangles)
    if mesh is not None:
        frame[GLASS_MESH_KEY] = mesh
    inputs = generator_inputs(frame, len(roles.glass), bounds)
    return PreviewFrame(gbuffer=gbuffer, images=images, camera=camera, inputs=inputs, milliseconds=milliseconds,
                        lights=scene_emitters(scene))


def scene_emitters(scene) -> tuple:
    """The scene's area lights and its point and spot lights with a radius, as glass_shading.Emitter, with the
    radiance Cycles gives them (power times 2^exposure, the light's colour; a colour temperature, an area
    light's spread and a light's node tree are not read). Sun lights are left out."""
    from .glass_shading import Emitter

    depsgraph = bpy.context.evaluated_depsgraph_get()
    emitters = []
    for obj in scene.objects:
        if obj.type != "LIGHT" or obj.hide_render:
            continue
        evaluated = obj.evaluated_get(depsgraph)
        light, matrix = evaluated.data, np.array(evaluated.matrix_world, np.float64)
        colour = np.array(light.color, np.float64) * light.energy * 2.0 ** float(getattr(light, "exposure", 0.0))
        facing = -matrix[:3, 2] / max(np.linalg.norm(matrix[:3, 2]), 1e-12)  # lights shine along their local -Z
        visible = {"glossy": bool(obj.visible_glossy), "transmission": bool(obj.visible_transmission)}
        if light.type == "AREA":
            stretched = light.shape in ("RECTANGLE", "ELLIPSE")
            u = matrix[:3, 0] * light.size / 2
            v = matrix[:3, 1] * (light.size_y if stretched else light.size) / 2
            ellipse = light.shape in ("DISK", "ELLIPSE")
            area = (np.pi if ellipse else 4.0) * np.linalg.norm(u) * np.linalg.norm(v)
            if area <= 0:
                continue
            emitters.append(Emitter("ellipse" if ellipse else "rectangle", tuple(matrix[:3, 3]),
                                    tuple(colour / (np.pi * area)), u=tuple(u), v=tuple(v), facing=tuple(facing),
                                    **visible))
        elif light.type in ("POINT", "SPOT") and light.shadow_soft_size > 0:
            radius = float(light.shadow_soft_size)
            emitters.append(Emitter("sphere", tuple(matrix[:3, 3]),
                                    tuple(colour / (4 * np.pi * np.pi * radius * radius)), facing=tuple(facing),
                                    radius=radius,
                                    cos_half=float(np.cos(light.spot_size / 2)) if light.type == "SPOT" else -1.0,
                                    **visible))
    return tuple(emitters)


SHADINGS = ("glass", "lookup")  # the default glass shading (DESIGN.md §8), and the bare lookup it replaced


def run_preview(scene, run_dir: str, to_images: bool = True, cycles_spp: int = 0, threads: int = 0,
                resolution: int = 0, compare: bool = False, samples: int = 0,
                shading: str = "glass", probe: bool | None = None) -> PreviewResult:
    """threads: onnxruntime's threads for B (0 = all cores); resolution: see preview_size; samples: see
    preview_samples; compare: also render EEVEE at its best, which the refraction is then composited over
    (without it, over the lit glass-free image: no glass shadows, and where B has no prediction the prior's
    stand-in point looked up, blurred, or the world for a B without the prior: shade_composite); shading: 'glass'
    (Fresnel, tint, absorption, roughness) or 'lookup' (the bare refracted lookup, for comparison); probe: follow
    the rays that leave the screen through render_scene_probe's SceneProbe (None: the scene's Scene Probe setting).

    The network stays loaded between previews (onnx_inference keeps its session while the file is
    unchanged); EEVEE keeps its compiled shaders. Every buffer depends on the view, so each preview
    renders them all (render.FrameRenderer.render_preview).
    """
    from ..formats.frames import SceneBounds, load_object_textures
    from ..image_space import analytic_prior
    from ..image_space.upsample import internal_factor
    from .onnx_inference import (needs_prior, open_run_generator, predict_rbuffer, prior_and_stand_in,
                                 trained_resolution)

    if shading not in SHADINGS:
        raise SsnrbError(f"unknown preview shading {shading!r}; choose one of {', '.join(SHADINGS)}")
    if probe is None:
        probe = bool(scene.ssnrb.preview_probe)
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
    size = preview_size(scene, resolution)
    samples = preview_samples(scene, samples)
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

    frame = render_preview_frame(scene, roles, bounds, size, samples, compare)
    milliseconds["eevee"] = frame.milliseconds
    gbuffer, images, camera, inputs = frame.gbuffer, frame.images, frame.camera, frame.inputs
    prior = stand_in = tables = None
    if needs_prior(network):  # a B on the analytic base: the image-space prior (image_space/analytic_prior.py)
        start = time.perf_counter()
        tables = analytic_prior.FrameTables(inputs, bounds)  # built once: the shading's mirrored rays reuse them
        prior, stand_in = prior_and_stand_in(network, inputs, tables, leaving_rays=probe)
        milliseconds["prior"] = (time.perf_counter() - start) * 1e3
    start = time.perf_counter()
    # Looked up in EEVEE's lit glass-free image (hybrid: the object textures where the point is hidden;
    # uv: the object textures, albedo only), so the R-buffer's texture is the refraction shown.
    # B sees the frame at the resolution it was trained at (image_space/upsample.internal_factor)
    factor = internal_factor(*inputs["glass_mask"].shape[-2:], trained_resolution(network))
    predicted = predict_rbuffer(network, inputs, object_textures, prior, screen=images["lit"].transpose(2, 0, 1),
                                factor=factor)
    milliseconds["B + projection + lookup"] = (time.perf_counter() - start) * 1e3

    start = time.perf_counter()
    mask = predicted["valid"][0].astype(bool)
    glass_mask = inputs["glass_mask"][0] > 0.5
    world = None
    if shading == "glass" and network.method in ("ssnrb", "hybrid"):
        world = world_environment(scene)
        milliseconds["world"] = (time.perf_counter() - start) * 1e3
        if probe:
            from .glass_shading import PROBE_STAGE

            start = time.perf_counter()
            with blender_output_kept_on_failure("preview's scene probe"):
                world = render_scene_probe(scene, roles, world)
            milliseconds[PROBE_STAGE] = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        # a B on the analytic base keeps the prior's opaque point where the prior failed, as bad as no refraction
        # (bench/results/table1.md), so those pixels count as having none (shade_composite says what they show)
        if prior is not None:
            from ..formats.frames import layout_slice
            from ..formats.refraction_prior import PRIOR_LAYOUT

            mask = mask & (prior[0, layout_slice(PRIOR_LAYOUT, "valid")][0] > 0.5)
        kept = None
        if network.method == "hybrid":  # its fallback pixels refract the object textures' lookup, unblurred
            valid = predicted["valid"][0].astype(bool)[..., None]
            kept = (np.asarray(predicted["fallback"])[0],
                    np.where(valid, predicted["rbuffer_texture"].transpose(1, 2, 0), 0.0))
        fallback = None if stand_in is None else StandIn.of(prior[0], stand_in[0])
        composite, shaded = shade_composite(frame, predicted["coordinates"], mask, glass_optics(roles), world,
                                            bounds, compare, fallback, kept, tables=tables)
        mask = glass_mask  # every glass pixel is shaded now
        refraction = shaded["glass"]
        milliseconds["shading"] = (time.perf_counter() - start) * 1e3  # the composite included
    else:
        refraction = np.where(mask[..., None], predicted["rbuffer_texture"].transpose(1, 2, 0), 0.0)
        composite = np.where(mask[..., None], refraction, images["eevee"] if compare else images["lit"])
        milliseconds["composite"] = (time.perf_counter() - start) * 1e3
    result = PreviewResult(composite=composite, eevee=images["eevee"], refraction=refraction, mask=mask,
                           glass_mask=glass_mask, milliseconds=milliseconds,
                           gbuffer=gbuffer, camera=camera, inputs=inputs, prediction=predicted, lit=images["lit"],
                           samples=samples, world=world)
    if cycles_spp:
        start = time.perf_counter()
        with blender_output_kept_on_failure("preview's Cycles reference"):
            result.cycles = render_cycles_reference(scene, roles, size, cycles_spp)
        milliseconds[f"cycles {cycles_spp} spp"] = (time.perf_counter() - start) * 1e3
    if to_images:
        from .preview_compositor import build_compositor

        refraction_image = _image_to_blender(REFRACTION_IMAGE, refraction, mask)
        _image_to_blender(PREVIEW_IMAGE, composite)
        # an image this preview did not render goes, so none of an earlier view is left to be taken for this one
        stored = {}
        for name, image in ((EEVEE_IMAGE, result.eevee), (CYCLES_IMAGE, result.cycles)):
            if image is not None:
                stored[name] = _image_to_blender(name, image)
            elif bpy.data.images.get(name) is not None:
                bpy.data.images.remove(bpy.data.images[name])
        cycles_image = stored.get(CYCLES_IMAGE)
        build_compositor(scene, refraction_image, cycles_image)
        remember_preview_view(scene, camera, size)
    return result


def view_signature(scene, size) -> str:
    """What a preview depends on besides the network: the camera's world matrix and lens, the frame size."""
    camera = scene.camera
    if camera is None:
        return ""
    values = [round(v, 5) for row in camera.matrix_world for v in row]
    data = camera.data
    values += [round(getattr(data, name, 0.0), 5) for name in ("lens", "ortho_scale", "shift_x", "shift_y")]
    return json.dumps({"camera": camera.name, "values": values, "size": list(size)})


def remember_preview_view(scene, camera: dict, size) -> None:
    """Stored with the scene's SSNRB settings, so the panel can say when the preview no longer shows this view."""
    settings = getattr(scene, "ssnrb", None)
    if settings is not None and hasattr(settings, "preview_view"):
        settings.preview_view = view_signature(scene, size)


def preview_is_stale(scene) -> bool:
    """A preview was made, and the camera (or the frame size) has changed since."""
    settings = getattr(scene, "ssnrb", None)
    stored = getattr(settings, "preview_view", "") if settings is not None else ""
    return bool(stored) and stored != view_signature(scene, preview_size(scene))
