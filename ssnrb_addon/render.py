"""Cycles calls for one frame: view layers, render settings, raw EXR -> contract channels."""

from __future__ import annotations

import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from ..formats.exr import read_exr
from . import apply_state, blender_compat, render_modes
from .glass_layers import GlassSurfaces, renderer_sample_offset
from .glass_shading import LIGHT_ROUGHNESS_LIMIT
from .scratch import Scratch

DATA_PASSES = ("use_pass_position", "use_pass_normal")
SMALLEST_WORLD_PROBE = "128"
# How a frame's glass layers are made (RenderJob.glass_surfaces): "auto" renders them in a Cycles export of a few
# glass objects (Cycles' own, a view layer each: cheap for a few) and casts them on the meshes otherwise.
GLASS_SURFACES = ("auto", "traced", "rendered")
RENDERED_UP_TO_OBJECTS = 2  # bench/results/export_objects.md: 1 object 0.091 s rendered, 0.083 traced; 10: 0.230, 0.098


@dataclass
class RenderJob:
    resolution: int
    texture_scale: int
    spp: int
    beauty: bool
    denoise: bool
    direct_samples: int = 1   # direct light is not a network input (EEVEE cannot match it); raise for R
    max_bounces: int = 32
    tir_reflections: int = 0  # total internal reflections a refraction target follows (0: the first ends it)
    engine: str = "CYCLES"    # BLENDER_EEVEE for the preview: same layers, rasterised, no refraction targets
    height: int = 0           # 0: square frames (datasets); the preview keeps the render's own aspect
    glass_surfaces: str = "auto"  # GLASS_SURFACES: ray-cast on the meshes (glass_layers.py), rendered, or by count
    glass_peels: bool = False  # ray-cast glass layers as depth peels (formats/glass_peels.py), not one per object

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.resolution, self.height or self.resolution


def _new_layer(scratch: Scratch, scene, name: str, mode: int, slot: int = -1, passes=(), aovs=()):
    layer = scene.view_layers.new(name)
    scratch.on_exit(lambda: scene.view_layers.remove(layer))
    layer[render_modes.MODE_PROPERTY] = float(mode)
    layer[render_modes.SLOT_PROPERTY] = float(slot)
    for attribute in passes:
        setattr(layer, attribute, True)
    for aov_name, aov_type in aovs:
        aov = layer.aovs.add()
        aov.name, aov.type = aov_name, aov_type
    return layer


@contextmanager
def hidden_from_camera(objects):
    """Objects invisible to camera rays (and so to the see-through bounces that follow them), restored after."""
    was_visible = [obj.visible_camera for obj in objects]
    try:
        for obj in objects:
            obj.visible_camera = False
        yield
    finally:
        for obj, visible in zip(objects, was_visible):
            obj.visible_camera = visible


def eevee_ray_tracing_at_best(scratch: Scratch, scene) -> dict:
    """EEVEE's ray tracing as the sweep's best setting has it (bench/results/eevee_sweep.md): screen-traced at full
    resolution, trace quality 0.25, EEVEE's ray denoiser. It also gives the opaque surfaces the light bounced off
    their neighbours, which the lit image the preview refracts needs to look like Cycles' (design_choices.md).
    -> the settings, for the record."""
    scratch.set(scene.eevee, "use_raytracing", True)
    scratch.set(scene.eevee, "ray_tracing_method", "SCREEN")
    options = getattr(scene.eevee, "ray_tracing_options", None)
    if options is not None:
        scratch.set(options, "resolution_scale", "1")
        scratch.set(options, "screen_trace_quality", 0.25)
        scratch.set(options, "use_denoise", True)
    return {"use_raytracing": True, "ray_tracing_method": "SCREEN", "resolution_scale": "1",
            "screen_trace_quality": 0.25, "use_denoise": True}


def eevee_refraction_at_best(scratch: Scratch, scene, samples: int = 0) -> dict:
    """EEVEE's own refraction switched on as an artist would for glass (../shared/IMAGE_SPACE_REFRACTION.md §2):
    ray tracing on, screen-traced at full resolution, trace quality 0.25 with EEVEE's ray denoiser, every
    instrumented glass material ray-traced and dithered (its sphere thickness left as Blender's default):
    bench eevee's best setting (bench/results/eevee_sweep.md) but for its TAA, which is ``samples`` (0: the
    scene's). Off, EEVEE shows glass as an opaque dark surface. -> the settings, for the record."""
    settings = {**eevee_ray_tracing_at_best(scratch, scene),
                "use_raytrace_refraction": True, "surface_render_method": "DITHERED"}
    if samples:
        scratch.set(scene.eevee, "taa_render_samples", int(samples))
    settings["taa_render_samples"] = scene.eevee.taa_render_samples
    for material in bpy.data.materials:
        if material.name.startswith("ssnrb_glass_"):
            scratch.set(material, "use_raytrace_refraction", True)
            scratch.set(material, "surface_render_method", "DITHERED")
    return settings


def world_is_uniform(world) -> bool:
    """A world that is one constant colour (no world, no nodes, or a Background node with nothing linked
    into it): EEVEE lights it the same through any world-probe resolution."""
    if world is None or world.node_tree is None:
        return True
    outputs = [n for n in world.node_tree.nodes if n.type == "OUTPUT_WORLD"]
    active = [n for n in outputs if n.is_active_output] or outputs
    if not active:
        return True
    links = active[0].inputs["Surface"].links
    if not links:
        return True
    source = links[0].from_node
    return (source.type == "BACKGROUND" and not any(socket.is_linked for socket in source.inputs)
            and not active[0].inputs["Volume"].is_linked)


LIT_SUPERSAMPLING_FROM = 8  # TAA samples: from here the preview's lit image is rendered at 2x2 pixels...
LIT_SUPERSAMPLING_MAX_PIXELS = 1 << 16  # ...in previews of at most this many pixels (256x256)


def lit_supersampling(samples: int, pixels: int, smooth_glass: bool = True) -> int:
    """How many times the preview's width and height the lit image is rendered at (with ``samples`` halved): a
    smooth glass magnifies what it refracts, so twice the texels sharpen it, and on software GL fewer samples of
    more pixels cost less (bench/results/design_choices.md). Not below 4 TAA samples, whose noise shows outside the
    glass; not without ``smooth_glass`` (a rough glass blurs its lookup over many texels, and loses by the halved
    samples); not in previews larger than LIT_SUPERSAMPLING_MAX_PIXELS, where EEVEE's cost follows pixels and the
    2x image takes longer than the 1x (512x288: 4 % nearer Cycles in the glass for 37 % more seconds)."""
    return 2 if (smooth_glass and samples >= LIT_SUPERSAMPLING_FROM
                 and pixels <= LIT_SUPERSAMPLING_MAX_PIXELS) else 1


def box_downsampled(image: np.ndarray, factor: int) -> np.ndarray:
    """HxWxC -> (H/factor)x(W/factor)xC: each block's mean (the preview pixel's samples)."""
    if factor == 1:
        return image
    height, width = image.shape[0] // factor, image.shape[1] // factor
    return image.reshape(height, factor, width, factor, -1).mean(axis=(1, 3)).astype(image.dtype)


class FrameRenderer:
    """Owns the view layers and settings of one export; renders frames into contract arrays."""

    def __init__(self, scratch: Scratch, scene, roles, job: RenderJob, position_offset):
        self.scene, self.roles, self.job = scene, roles, job
        self.position_offset = np.asarray(position_offset, dtype=np.float64)
        self.scratch = scratch
        for layer in scene.view_layers:
            scratch.set(layer, "use", False)
        self.layers = {
            "opaque": _new_layer(scratch, scene, "opaque", render_modes.MODE_OPAQUE,
                                 passes=DATA_PASSES + ("use_pass_z", "use_pass_diffuse_direct"),
                                 aovs=((render_modes.AOV_ALBEDO, "COLOR"), (render_modes.AOV_ROUGHNESS, "VALUE"),
                                       (render_modes.AOV_UV, "COLOR"), (render_modes.AOV_INDEX, "VALUE"))),
            "target_position": _new_layer(scratch, scene, "target_position", render_modes.MODE_TARGET_POSITION),
            "target_uvindex": _new_layer(scratch, scene, "target_uvindex", render_modes.MODE_TARGET_UVINDEX),
            "target_albedo": _new_layer(scratch, scene, "target_albedo", render_modes.MODE_TARGET_ALBEDO),
            "screen": _new_layer(scratch, scene, "screen", render_modes.MODE_SCREEN),
            "beauty": _new_layer(scratch, scene, "beauty", render_modes.MODE_BEAUTY),
        }
        self.layers["opaque"].samples = job.direct_samples
        # The glass layers are cast on the meshes (glass_layers.py) or rendered (GLASS_SURFACES): rendered, Cycles
        # sums AOVs along transparent bounces, so there one layer per glass object holds both of its sides; EEVEE's
        # dithered transparency writes nothing where it lets the ray through: a layer per side there.
        self.glass_layer_per_side = job.engine != "CYCLES"
        if job.glass_surfaces not in GLASS_SURFACES:
            raise ValueError(f"RenderJob.glass_surfaces: one of {GLASS_SURFACES}, not {job.glass_surfaces!r}")
        self.glass_traced = job.glass_surfaces == "traced" or (
            job.glass_surfaces == "auto" and (job.engine != "CYCLES" or len(roles.glass) > RENDERED_UP_TO_OBJECTS))
        for glass in ([] if self.glass_traced else roles.glass):
            if self.glass_layer_per_side:
                for side, mode in (("front", render_modes.MODE_GLASS_FRONT), ("back", render_modes.MODE_GLASS_BACK)):
                    self.layers[f"glass{glass.slot}_{side}"] = _new_layer(
                        scratch, scene, f"glass{glass.slot}_{side}", mode, slot=glass.slot, passes=DATA_PASSES)
            else:
                self.layers[f"glass{glass.slot}"] = _new_layer(
                    scratch, scene, f"glass{glass.slot}", render_modes.MODE_GLASS_BACK, slot=glass.slot, passes=DATA_PASSES,
                    aovs=((render_modes.AOV_FRONT_POSITION, "COLOR"), (render_modes.AOV_FRONT_NORMAL, "COLOR"),
                          (render_modes.AOV_FRONT_COVERAGE, "VALUE")))
        self.with_targets = job.engine == "CYCLES"
        self.data_layers = [n for n in self.layers if n not in ("screen", "beauty")
                            and (self.with_targets or not n.startswith("target_"))]
        self.glass_layers = [n for n in self.data_layers if n.startswith("glass")]
        self.glass_objects = [scene.objects[g.name] for g in roles.glass]
        self.opaque_objects = [scene.objects[name] for name in roles.opaque]
        self.scene_samples = scene.eevee.taa_render_samples  # the artist's, before the data renders' 1
        self._configure_common()
        if job.engine != "CYCLES":
            self._configure_eevee()
        self.tmp = tempfile.TemporaryDirectory(prefix="ssnrb-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
        scratch.on_exit(self.tmp.cleanup)
        self.lights = [scene.objects[name] for name in roles.lights]
        self.glass_surfaces = GlassSurfaces(scene, roles) if self.glass_traced else None
        self.glass_triangles = None  # the last traced frame's world triangles per glass slot, for glass_mesh_array

    def _configure_common(self):
        s, r, c = self.scratch, self.scene.render, self.scene.cycles
        s.set(r, "engine", "CYCLES")
        s.set(r, "resolution_percentage", 100)
        for name in ("resolution_x", "resolution_y", "filepath"):  # each render sets them; the artist's come back
            s.set(r, name, getattr(r, name))
        s.set(r, "pixel_aspect_x", 1.0)
        s.set(r, "pixel_aspect_y", 1.0)
        s.set(r, "use_border", False)
        s.set(r, "use_compositing", False)
        s.set(r, "use_sequencer", False)
        s.set(r, "use_motion_blur", False)
        s.set(r, "use_persistent_data", True)
        fmt = r.image_settings
        blender_compat.set_multilayer_exr(s.set, fmt)
        s.set(fmt, "color_depth", "32")
        s.set(fmt, "exr_codec", "NONE")
        s.set(c, "use_adaptive_sampling", False)
        s.set(c, "use_animated_seed", False)
        for attribute in ("max_bounces", "transmission_bounces", "transparent_max_bounces"):
            s.set(c, attribute, max(getattr(c, attribute), self.job.max_bounces))
        # What a data render must be, restored after each beauty render.
        self.data_settings = [
            (c, "samples", 1), (c, "use_denoising", False), (c, "seed", 0),
            (c, "pixel_filter_type", "BOX"), (c, "filter_width", 0.01),
            (c, "sample_clamp_direct", 0.0), (c, "sample_clamp_indirect", 0.0),  # BLENDER_5_NOTES §12
            (c, "blur_glossy", 0.0), (r, "film_transparent", True),
            # Data layers need transmission (targets), the mirror at a total internal reflection (targets;
            # a glossy bounce, so tir_reflections of them per path: 0 ends the path there) and direct light
            # (opaque layer) only.
            (c, "diffuse_bounces", 0), (c, "glossy_bounces", self.job.tir_reflections), (c, "volume_bounces", 0),
        ]
        self.beauty_settings = [(owner, name, getattr(owner, name)) for owner, name, _ in self.data_settings]
        for owner, name, value in self.data_settings:
            s.set(owner, name, value)

    def _configure_eevee(self):
        """EEVEE at 1 TAA sample: data passes at pixel centres; dithered transparency hides
        what a layer must not see, as Transparent BSDF does for Cycles (BLENDER_5_NOTES §13)."""
        s = self.scratch
        s.set(self.scene.render, "engine", blender_compat.EEVEE_ENGINE)
        s.set(self.scene.eevee, "taa_render_samples", 1)
        for material in bpy.data.materials:
            if material.name.startswith("ssnrb_"):
                s.set(material, "surface_render_method", "DITHERED")

    def render_preview(self, compare: bool = True, uniform_world: bool = False,
                       samples: int = 0) -> tuple[dict, dict]:
        """EEVEE, in up to three calls: -> (decoded G-buffer, {'lit', 'direct', 'eevee'} HxWx3 images ('eevee'
        None unless ``compare``), 'samples', 'seconds' per call).

        Shadows, a large world probe and ray tracing each cost an EEVEE call a fixed time per view
        layer on software GL (bench/results/design_choices.md), so each call gets only what it
        needs: the data layers (glass and opaque G-buffers, at 1 TAA sample so every pass holds the
        pixel centre's surface, on a transparent film so coverage is the alpha) neither shadows nor
        more than the smallest probe; the lit glass-free image the refraction is looked up in, the
        scene's own lighting and world, at ``samples`` TAA samples (0: the scene's EEVEE samples) with
        EEVEE's ray tracing (the bounced light that makes it look like Cycles' lighting), or at 2x2 pixels with
        half of them (lit_supersampling: 'lookup' holds it, 'lit' its block means);
        the comparison beauty, EEVEE at its best (eevee_refraction_at_best) at the same samples. A
        ``uniform_world`` (world_is_uniform) lights the same through the smallest probe, so every
        call takes it.
        """
        size, eevee, world = self.job.size, self.scene.eevee, self.scene.world
        samples = int(samples or self.scene_samples)

        def small_probe(scratch):
            if world is not None:
                scratch.set(world, "probe_resolution", SMALLEST_WORLD_PROBE)

        def shown(scratch):
            scratch.set(self.scene.render, "film_transparent", False)  # the world is part of the picture
            scratch.set(eevee, "taa_render_samples", samples)
            if uniform_world:
                small_probe(scratch)

        seconds = {}
        start = time.perf_counter()
        with Scratch() as unlit:
            unlit.set(eevee, "use_shadows", False)
            small_probe(unlit)
            raw = self._render(self.glass_layers + ["opaque"], size, "preview_data")
        if self.glass_traced:
            raw.update(self._traced_glass())
        seconds["data"] = time.perf_counter() - start
        start = time.perf_counter()
        width, height = size
        smooth = any(getattr(g, "roughness", 0.0) <= LIGHT_ROUGHNESS_LIMIT for g in self.roles.glass)
        factor = lit_supersampling(samples, width * height, smooth)
        with Scratch() as lit:
            shown(lit)
            lit.set(eevee, "taa_render_samples", -(-samples // factor))  # rounded up
            # the data layers' one sample (the layer's own override) would hold the lit image at one too
            lit.set(self.layers["opaque"], "samples", eevee.taa_render_samples)
            eevee_ray_tracing_at_best(lit, self.scene)  # the light the walls bounce, as Cycles has it
            lit_raw = self._render(["opaque"], (width * factor, height * factor), "preview_lit")
        seconds["lit"] = time.perf_counter() - start
        fine = np.stack([lit_raw[f"opaque.Combined.{c}"] for c in "RGB"], axis=-1)
        images = {"lit": box_downsampled(fine, factor), "lookup": fine if factor > 1 else None,
                  "direct": box_downsampled(np.stack([lit_raw[f"opaque.Diffuse Direct.{c}"] for c in "RGB"],
                                                     axis=-1), factor),
                  "eevee": None, "samples": samples, "seconds": seconds}
        if compare:
            start = time.perf_counter()
            with Scratch() as best:
                shown(best)
                eevee_refraction_at_best(best, self.scene, samples)
                best_raw = self._render(["beauty"], size, "preview_eevee")
            images["eevee"] = np.stack([best_raw[f"beauty.Combined.{c}"] for c in "RGB"], axis=-1)
            seconds["eevee"] = time.perf_counter() - start
        gbuffer = self.decode(raw)
        for c in "rgb":  # the lit call's direct light, with the scene's shadows
            gbuffer[f"direct.{c}"] = images["direct"][..., "rgb".index(c)].astype(np.float32)
        return gbuffer, images

    def _apply(self, settings):
        for owner, name, value in settings:
            setattr(owner, name, value)

    def _render(self, layer_names, size, tag) -> dict[str, np.ndarray]:
        """size: the square side, or (width, height)."""
        for name, layer in self.layers.items():
            layer.use = name in layer_names
        width, height = (size, size) if isinstance(size, int) else size
        self.scene.render.resolution_x, self.scene.render.resolution_y = int(width), int(height)
        path = Path(self.tmp.name) / f"{tag}.exr"
        self.scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True, scene=self.scene.name)
        channels = blender_compat.canonical_channels(read_exr(path))
        path.unlink()
        return channels

    def render_data(self) -> dict[str, np.ndarray]:
        """Raw channels of every data layer at the frame resolution.

        Traced glass layers (glass_layers.py) arrive decoded, as ``glass{slot}.*`` contract channels.
        Rendered ones have a Cycles call of their own with the opaque objects hidden from camera rays:
        those layers see through opaque surfaces anyway, and a hidden object costs no transparent bounce
        (the pixels are the same, the call is faster).
        """
        if self.glass_traced:  # no glass among the data layers
            raw = self._render(self.data_layers, self.job.size, "data")
            raw.update(self._traced_glass(raw))
            return raw
        if self.glass_layer_per_side:
            return self._render(self.data_layers, self.job.size, "data")
        raw = self._render([n for n in self.data_layers if n not in self.glass_layers], self.job.size, "data")
        with hidden_from_camera(self.opaque_objects):
            raw.update(self._render(self.glass_layers, self.job.size, "glass"))
        return raw

    def _traced_glass(self, raw: dict | None = None) -> dict[str, np.ndarray]:
        """The glass layers of the current view cast on the meshes, decoded (GlassSurfaces.layers); with the raw
        channels of a Cycles data render, through the pixel point its samples take (renderer_sample_offset)."""
        width, height = self.job.size
        camera = apply_state.camera_record(self.scene, self.roles.camera, width, height)
        offset = (0.0, 0.0)
        if raw is not None and self.job.engine == "CYCLES":
            positions = np.stack([raw[f"opaque.Position.{axis}"] for axis in "XYZ"], axis=-1)
            offset = renderer_sample_offset(positions, raw["opaque.Combined.A"] > 0.5, camera)
        channels = self.glass_surfaces.layers(camera, width, height, offset, as_peels=self.job.glass_peels)
        self.glass_triangles = self.glass_surfaces.last_triangles
        return channels

    def render_screen(self) -> dict[str, np.ndarray]:
        """Raw channels of the k x screen texture; glass, see-through in that layer, is hidden from the camera."""
        with hidden_from_camera(self.glass_objects):
            return self._render(["screen"], self.job.resolution * self.job.texture_scale, "screen")

    def _set_lights_visible(self, visible: bool):
        for light in self.lights:
            light.visible_camera = visible
            light.visible_transmission = visible
            light.visible_glossy = visible

    def render_frame(self, frame_seed: int) -> tuple[dict, dict, dict | None, dict]:
        """Returns (G-buffer channels, screen channels, beauty channels or None, seconds per call)."""
        job, timings = self.job, {}
        light_state = [(l.visible_camera, l.visible_transmission, l.visible_glossy) for l in self.lights]
        self._set_lights_visible(False)
        try:
            start = time.perf_counter()
            raw = self.render_data()
            timings["data"] = time.perf_counter() - start
            start = time.perf_counter()
            screen_raw = self.render_screen()
            timings["screen"] = time.perf_counter() - start
        finally:
            for light, (camera, transmission, glossy) in zip(self.lights, light_state):
                light.visible_camera, light.visible_transmission, light.visible_glossy = camera, transmission, glossy
        beauty = None
        if job.beauty:
            start = time.perf_counter()
            beauty = self.render_beauty(job.spp, job.denoise, frame_seed, "beauty")
            timings["beauty"] = time.perf_counter() - start
        return self.decode(raw), self.decode_screen(screen_raw), beauty, timings

    def render_beauty(self, spp: int, denoise: bool, seed: int, name: str) -> dict[str, np.ndarray]:
        """Cycles' path-traced image of the current state under the scene's own settings: {name.r/g/b}."""
        self._apply(self.beauty_settings)
        cycles = self.scene.cycles
        cycles.samples = spp
        cycles.use_denoising = denoise
        cycles.seed = seed % (2 ** 31 - 1)
        try:
            raw = self._render(["beauty"], self.job.size, name)
        finally:
            self._apply(self.data_settings)
        return {f"{name}.{c.lower()}": raw[f"beauty.Combined.{c}"] for c in "RGB"}

    def decode_screen(self, raw) -> dict[str, np.ndarray]:
        # In MODE_SCREEN every opaque surface emits its albedo, so Combined is the albedo itself.
        return {f"screen.albedo.{c.lower()}": raw[f"screen.Combined.{c}"] for c in "RGB"}

    def decode(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        coverage = raw["opaque.Combined.A"] > 0.5
        out["opaque.coverage"] = coverage.astype(np.float32)
        for axis in "XYZ":
            out[f"opaque.position.{axis.lower()}"] = np.where(coverage, raw[f"opaque.Position.{axis}"], 0)
            out[f"opaque.normal.{axis.lower()}"] = np.where(coverage, raw[f"opaque.Normal.{axis}"], 0)
        for c in "RGB":
            out[f"opaque.albedo.{c.lower()}"] = np.where(coverage, raw[f"opaque.{render_modes.AOV_ALBEDO}.{c}"], 0)
            out[f"direct.{c.lower()}"] = raw[f"opaque.Diffuse Direct.{c}"]
        out["opaque.roughness"] = np.where(coverage, raw[f"opaque.{render_modes.AOV_ROUGHNESS}.X"], 0)
        out["opaque.depth"] = np.where(coverage, raw["opaque.Depth.Z"], 0)  # background depth is 1e10
        out["opaque.uv.u"] = np.where(coverage, raw[f"opaque.{render_modes.AOV_UV}.R"], 0)
        out["opaque.uv.v"] = np.where(coverage, raw[f"opaque.{render_modes.AOV_UV}.G"], 0)
        out["opaque.object_index"] = np.where(coverage, np.rint(raw[f"opaque.{render_modes.AOV_INDEX}.X"]), 0)

        if self.glass_traced:  # decoded already
            out.update({name: value for name, value in raw.items() if name.startswith(("glass", "peel"))})
        for glass in ([] if self.glass_traced else self.roles.glass):
            prefix = f"glass{glass.slot}"
            if self.glass_layer_per_side:
                front, back = f"{prefix}_front", f"{prefix}_back"
                seen = raw[f"{front}.Combined.A"] > 0.5
                front_position = {axis: raw[f"{front}.Position.{axis}"] for axis in "XYZ"}
                front_normal = {axis: raw[f"{front}.Normal.{axis}"] for axis in "XYZ"}
            else:
                back = prefix
                seen = raw[f"{back}.{render_modes.AOV_FRONT_COVERAGE}.X"] > 0.5
                front_position = {axis: raw[f"{back}.{render_modes.AOV_FRONT_POSITION}.{c}"] for axis, c in zip("XYZ", "RGB")}
                front_normal = {axis: raw[f"{back}.{render_modes.AOV_FRONT_NORMAL}.{c}"] for axis, c in zip("XYZ", "RGB")}
            seen_back = raw[f"{back}.Combined.A"] > 0.5
            out[f"{prefix}.coverage"] = seen.astype(np.float32)
            out[f"{prefix}.ior"] = np.where(seen, np.float32(glass.ior), 0).astype(np.float32)
            for axis in "XYZ":
                a = axis.lower()
                out[f"{prefix}.front.position.{a}"] = np.where(seen, front_position[axis], 0)
                out[f"{prefix}.front.normal.{a}"] = np.where(seen, front_normal[axis], 0)
                out[f"{prefix}.back.position.{a}"] = np.where(seen_back, raw[f"{back}.Position.{axis}"], 0)
                # Cycles turns normals towards the ray on back faces; the contract wants them outward.
                out[f"{prefix}.back.normal.{a}"] = np.where(seen_back, -raw[f"{back}.Normal.{axis}"], 0)

        if not self.with_targets:
            return {name: np.asarray(value, dtype=np.float32) for name, value in out.items()}
        encoded = np.stack([raw[f"target_position.Combined.{c}"] for c in "RGB"], axis=-1).astype(np.float64)
        valid = encoded.min(axis=-1) > 0.5  # every component is >= 1 for a hit, 0 when nothing was reached
        position = np.where(valid[..., None], encoded - self.position_offset, 0.0)
        out["target.valid"] = valid.astype(np.float32)
        for i, axis in enumerate("xyz"):
            out[f"target.position.{axis}"] = position[..., i].astype(np.float32)
        out["target.uv.u"] = np.where(valid, raw["target_uvindex.Combined.R"], 0)
        out["target.uv.v"] = np.where(valid, raw["target_uvindex.Combined.G"], 0)
        out["target.object_index"] = np.where(valid, np.rint(raw["target_uvindex.Combined.B"]), 0)
        for c in "RGB":
            out[f"target.albedo.{c.lower()}"] = np.where(valid, raw[f"target_albedo.Combined.{c}"], 0)
        return {name: np.asarray(value, dtype=np.float32) for name, value in out.items()}
