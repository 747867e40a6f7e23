"""Helpers for tests that drive bpy in this process."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ssnrb import ensure_registered


def write_scene(path: Path, **options) -> Path:
    ensure_registered()
    from ssnrb.ssnrb_addon.scenes.slab_and_sphere import write_test_scene

    write_test_scene(str(path), **options)
    return path


def scene_variant(tmp_path: Path, name: str, change) -> Path:
    """The test scene with ``change(bpy)`` applied, saved as tmp_path/<name>.blend."""
    import bpy

    from ssnrb.ssnrb_addon.scenes.slab_and_sphere import build_test_scene

    ensure_registered()
    build_test_scene()
    change(bpy)
    path = tmp_path / f"{name}.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def export(blend: Path, out: Path, *extra: str, frames: int = 2, res: int = 32) -> int:
    from ssnrb.cli import main

    return main(["export", str(blend), "--out", str(out), "--frames", str(frames), "--res", str(res),
                 "--spp", "2", *extra])


def template_preview(template: str, samples: int, compare: bool, size: int = 64, reference_spp: int = 64) -> dict:
    """A built-in template's preview at ``size`` px in this process's bpy: EEVEE's buffers, the prior (its channels,
    points and stand-in with its leaving rays), the world map and the scene probe, and a denoised Cycles render of
    the same view, the pieces preview.shade_composite takes."""
    from ssnrb.image_space.analytic_prior import prior_channels_and_stand_in
    from ssnrb.ssnrb_addon.preview import (StandIn, glass_optics, preview_size, render_cycles_reference,
                                          render_preview_frame, render_scene_probe, world_environment)
    from ssnrb.ssnrb_addon.scenes.builtin import template_with_roles

    ensure_registered()
    scene, roles, bounds = template_with_roles(template)
    pixels = preview_size(scene, size)
    frame = render_preview_frame(scene, roles, bounds, pixels, samples, compare)
    prior, stand_in = prior_channels_and_stand_in(frame.inputs, bounds, leaving_rays=True)
    glass = frame.inputs["glass_mask"][0] > 0.5
    world = world_environment(scene)
    return {"frame": frame, "bounds": bounds, "glass": glass, "valid": (prior[0, 5] > 0.5) & glass,
            "points": bounds.denormalise(prior[0, 0:3]), "stand_in": StandIn.of(prior[0], stand_in[0]),
            "prior": prior[0], "reference": render_cycles_reference(scene, roles, pixels, reference_spp, denoise=True),
            "optics": glass_optics(roles), "world": world, "probe": render_scene_probe(scene, roles, world),
            "scene": scene, "roles": roles, "size": pixels}
