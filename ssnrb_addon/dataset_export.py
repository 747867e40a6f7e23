"""Dataset export: gather and check everything, then render frame after frame.

A pipeline of small steps with plain data in between (see STYLE.md): settings ->
roles -> manifest -> per frame (sample state, apply, camera, render, write).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..errors import SsnrbError
from ..formats import contract, dataset_folder, glass_peels
from . import apply_state, object_textures, render_modes, roles as roles_module
from .console_log import blender_output_to, errors_name_the_log
from .render import GLASS_SURFACES, FrameRenderer, RenderJob
from ..vocabulary import PRESETS
from .glass_mesh import glass_mesh_array
from ..image_space.mesh_trace import MESH_TRIANGLE_LIMIT
from .sampling import sample_state
from .scratch import Scratch

RESOLUTION_RANGE = (8, 4096)
TEXTURE_SCALE_RANGE = (1, 8)
SPP_RANGE = (1, 65536)


@dataclass
class ExportSettings:
    out: str
    preset: str = "draft"
    frames: int | None = None
    resolution: int | None = None
    texture_scale: int = 4
    spp: int | None = None
    seed: int = 0
    shard: tuple[int, int] = (0, 1)
    beauty: bool = True
    denoise: bool = False
    reference_spp: int | None = None  # test frames' reference beauty; None: the preset's, 0: none
    reference_denoise: bool = False
    tir_reflections: int | None = None  # None: the scene's SSNRB setting (0: a total internal reflection ends a path)
    glass_surfaces: str = "auto"  # render.GLASS_SURFACES: rendered for a few glass objects, ray-cast on the meshes above

    def resolved(self) -> "ExportSettings":
        if self.preset not in PRESETS:
            raise SsnrbError(f"unknown preset {self.preset!r}: choose one of {', '.join(PRESETS)}")
        base = PRESETS[self.preset]
        done = ExportSettings(**{**asdict(self), "shard": tuple(self.shard)})
        done.frames = self.frames or base["frames"]
        done.resolution = self.resolution or base["resolution"]
        done.spp = self.spp or base["spp"]
        done.reference_spp = base["reference_spp"] if self.reference_spp is None else self.reference_spp
        if done.glass_surfaces not in GLASS_SURFACES:
            raise SsnrbError(f"unknown glass surfaces {done.glass_surfaces!r}: choose one of {', '.join(GLASS_SURFACES)}")
        if not done.beauty:
            done.reference_spp = 0
        if done.reference_spp and not SPP_RANGE[0] <= done.reference_spp <= SPP_RANGE[1]:
            raise SsnrbError(f"reference spp {done.reference_spp!r} is out of range: use 0 (none) or "
                             f"{SPP_RANGE[0]}..{SPP_RANGE[1]}")
        for name, (low, high) in (("resolution", RESOLUTION_RANGE), ("texture_scale", TEXTURE_SCALE_RANGE),
                                  ("spp", SPP_RANGE)):
            value = getattr(done, name)
            if not isinstance(value, int) or not low <= value <= high:
                raise SsnrbError(f"{name.replace('_', ' ')} {value!r} is out of range: use {low}..{high}")
        if done.resolution * done.texture_scale > 16384:
            raise SsnrbError(f"screen texture {done.resolution}x{done.texture_scale} px is above 16384: lower "
                             f"--res or --texture-scale")
        if done.frames < 1:
            raise SsnrbError("frames must be at least 1")
        if done.tir_reflections is not None and not 0 <= done.tir_reflections <= MAX_TIR_REFLECTIONS:
            raise SsnrbError(f"internal reflections {done.tir_reflections!r} is out of range: use "
                             f"0..{MAX_TIR_REFLECTIONS}")
        index, count = done.shard
        if count < 1 or not 0 <= index < count:
            raise SsnrbError(f"shard {index}/{count}: need 0 <= i < N")
        return done


@dataclass
class ExportSummary:
    out: str
    rendered: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    references: list[int] = field(default_factory=list)  # test frames whose reference beauty was rendered
    seconds: float = 0.0
    seconds_per_call: dict = field(default_factory=dict)
    log: str | None = None  # Blender's console output, kept out of the terminal
    screen_space_glass: list[str] = field(default_factory=list)  # glass the prior cannot trace inside its triangles

    def one_line(self) -> str:
        references = f", {len(self.references)} reference(s) rendered" if self.references else ""
        renders = len(self.rendered) + len(self.references)
        screen_space = ""
        if self.screen_space_glass:
            names = ", ".join(self.screen_space_glass[:4]) + (f" and {len(self.screen_space_glass) - 4} more"
                                                              if len(self.screen_space_glass) > 4 else "")
            screen_space = (f"; the prior traces {names} in screen space (over {MESH_TRIANGLE_LIMIT} triangles, or "
                            f"the largest of many: Decimate them to trace inside their triangles)")
        return (f"{len(self.rendered)} frame(s) rendered, {len(self.skipped)} already done{references}, "
                f"{self.seconds / max(renders, 1):.2f} s per {'frame' if not self.references else 'render'} "
                f"-> {self.out}{screen_space}")


MAX_TIR_REFLECTIONS = 32  # Cycles' max_bounces for the data renders (render.RenderJob)


def settings_from_scene(scene) -> ExportSettings:
    s = scene.ssnrb
    return ExportSettings(out=bpy.path.abspath(s.output_dir), preset=s.preset.lower(), frames=s.frames or None,
                          resolution=s.resolution or None, texture_scale=s.texture_scale, spp=s.spp or None,
                          seed=s.seed)


def build_manifest(scene, roles, settings: ExportSettings, bounds: dict, scene_file: str | None) -> dict:
    frames = {str(i): {"seed": contract.frame_seed(settings.seed, i), "status": "pending",
                       "split": contract.split_of(i)} for i in range(settings.frames)}
    return {
        "schema": contract.SCHEMA,
        "schema_version": contract.SCHEMA_VERSION,
        "scene": {"name": scene.name, "file": scene_file, "content_hash": roles_module.content_hash(scene, roles)},
        "blender_version": bpy.app.version_string,
        "settings": {"resolution": settings.resolution, "texture_scale": settings.texture_scale,
                     "spp": settings.spp, "base_seed": settings.seed, "frames": settings.frames,
                     "beauty": settings.beauty, "denoise": settings.denoise,
                     # only where targets follow reflections, so a dataset from before the setting still resumes
                     **({"tir_reflections": settings.tir_reflections} if settings.tir_reflections else {})},
        "glass": [{"slot": g.slot, "id": g.stable_id, "name": g.name, "ior": g.ior} for g in roles.glass],
        # not in the fingerprint: a dataset from before the peels resumes in its own layout
        "glass_layout": contract.GLASS_LAYOUT_PEELS,
        "roles": roles_module.resolved_role_record(roles),
        "opaque_objects": [{"index": roles.opaque_index(n), "name": n,
                            "texture": object_textures.texture_relpath(roles.opaque_index(n))
                            if object_textures.has_uv(scene.objects[n]) else None} for n in roles.opaque],
        "bounds": bounds,
        "variation": roles.variation,
        "frames": frames,
    }


def export_scene(scene, settings: ExportSettings, progress=None, scene_file: str | None = None,
                 announce=None) -> ExportSummary:
    """Render the frames of this shard that are not done yet. The scene is left as it was.

    Blender's console output goes to the dataset's export log meanwhile; `progress(done, total, timings)`
    runs in that time with sys.stderr on the terminal (a progress bar made there must be closed there).
    `announce(line)` hears, before anything else, which glass role Auto found by material (if any).
    """
    settings = settings.resolved()
    if settings.tir_reflections is None:
        settings.tir_reflections = scene.ssnrb.tir_reflections
    out = Path(settings.out).resolve()
    roles = roles_module.gather_roles(scene)            # every input error surfaces here ...
    found_line = roles_module.found_glass_line(roles)
    if announce is not None and found_line:
        announce(found_line)
    bounds = roles_module.scene_bounds(scene, roles)
    dataset_folder.prepare_folder(out)                  # ... or here, before any render
    manifest = dataset_folder.open_or_create_manifest(out, build_manifest(scene, roles, settings, bounds, scene_file))
    index, count = settings.shard
    mine = [i for i in range(settings.frames) if i % count == index]
    todo = [i for i in mine if not dataset_folder.frame_is_done(out, i)]
    wanted_reference = {"spp": settings.reference_spp, "denoise": settings.reference_denoise}
    references = [i for i in mine if settings.reference_spp and contract.split_of(i) == contract.REFERENCE_SPLIT
                  and (i in todo or dataset_folder.reference_settings(out, i) != wanted_reference)]
    summary = ExportSummary(out=str(out), skipped=[i for i in mine if i not in todo])
    dataset_folder.remove_stale_staging(out, todo)
    if summary.skipped:  # a kill between a frame's rename into place and its mark leaves it "pending"
        dataset_folder.mark_frames_done(out, summary.skipped)
    if not todo and not references and all(o["texture"] is None or (out / o["texture"]).is_file()
                                           for o in manifest["opaque_objects"]):
        return summary
    # Every emitted position gets this offset so that (0, 0, 0) can mean "nothing was hit".
    position_offset = [1.0 - v for v in bounds["min"]]
    job = RenderJob(resolution=settings.resolution, texture_scale=settings.texture_scale, spp=settings.spp,
                    beauty=settings.beauty, denoise=settings.denoise, tir_reflections=settings.tir_reflections or 0,
                    glass_surfaces=settings.glass_surfaces,
                    # traced glass layers come as the file's depth peels; rendered ones are packed per frame
                    glass_peels=contract.glass_layout(manifest) == contract.GLASS_LAYOUT_PEELS)
    summary.log = str(export_log_path(out, settings.shard))
    start = time.perf_counter()
    with errors_name_the_log(summary.log, "rendering"), \
            blender_output_to(summary.log, f"export of scene '{scene.name}', shard {index}/{count}"):
        _render_frames(scene, roles, settings, manifest, out, todo, references, position_offset, job, summary,
                       progress)
    summary.seconds = time.perf_counter() - start
    summary.seconds_per_call = {k: float(np.median(v)) for k, v in summary.seconds_per_call.items()}
    return summary


def export_log_path(dataset: Path, shard: tuple[int, int]) -> Path:
    """Where Blender's console output of an export goes: one log per shard, since shards may share a folder."""
    index, count = shard
    return dataset / ("export.log" if count == 1 else f"export.shard{index}of{count}.log")


def _render_frames(scene, roles, settings: ExportSettings, manifest: dict, out: Path, todo: list[int],
                   references: list[int], position_offset, job: RenderJob, summary: ExportSummary, progress) -> None:
    """Each frame of ``todo``, then the reference beauty of each frame of ``references`` (test frames: new
    ones, and finished ones whose reference is missing or of other settings), in frame order."""
    with Scratch() as scratch:
        apply_state.remember_transforms(scratch, scene, roles)
        render_modes.instrument_objects(scratch, scene, roles, position_offset)
        render_modes.instrument_world(scratch, scene)
        object_textures.bake_object_textures(scratch, scene, roles, out, settings.resolution * settings.texture_scale)
        renderer = FrameRenderer(scratch, scene, roles, job, position_offset)
        work = sorted(set(todo) | set(references))
        # apply_state keeps the camera's scale from its current matrix, whose float rounding would pass from
        # frame to frame: each frame starts from the scene's camera, so a frame is the same in a resumed export
        camera_start = roles.camera.matrix_world.copy()
        for done_count, frame_index in enumerate(work):
            frame_seed = manifest["frames"][str(frame_index)]["seed"]
            state = sample_state(roles.variation, settings.seed, frame_index)
            roles.camera.matrix_world = camera_start
            apply_state.apply_state(scene, roles, state)
            timings = {}
            if frame_index in todo:
                camera = apply_state.camera_record(scene, roles.camera, settings.resolution)
                gbuffer, screen, beauty, timings = renderer.render_frame(frame_seed)
                meta = {"frame_index": frame_index, "seed": frame_seed, "camera": camera, "state": state,
                        "render_seconds": timings}
                if job.glass_peels and any(f"glass{g.slot}.coverage" in gbuffer for g in roles.glass):
                    gbuffer = glass_peels.pack(gbuffer, [g.slot for g in roles.glass], np.asarray(camera["view"]))
                left_out = set()
                dataset_folder.write_frame(out, frame_index, gbuffer, screen, beauty, meta,
                                           glass_mesh=glass_mesh_array(scene, roles, renderer.glass_triangles,
                                                                       left_out))
                summary.screen_space_glass = sorted(set(summary.screen_space_glass)
                                                    | {roles.glass[slot].name for slot in left_out})
                dataset_folder.mark_frames_done(out, [frame_index])
                summary.rendered.append(frame_index)
            if frame_index in references:
                start = time.perf_counter()
                # its own seed: the reference's noise is independent of the beauty's
                reference = renderer.render_beauty(settings.reference_spp, settings.reference_denoise,
                                                   frame_seed + 1, "reference")
                dataset_folder.write_reference(out, frame_index, reference,
                                               {"spp": settings.reference_spp, "denoise": settings.reference_denoise})
                summary.references.append(frame_index)
                timings = {**timings, "reference": time.perf_counter() - start}
            for key, value in timings.items():
                summary.seconds_per_call.setdefault(key, []).append(value)
            if progress is not None:
                progress(done_count + 1, len(work), timings)
