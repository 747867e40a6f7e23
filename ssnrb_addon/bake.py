"""Bake from Blender data: gather settings, save a scratch copy of the scene, plan the job.

The user's .blend is never touched: the children read a copy saved with `copy=True`
(the open file keeps its own path and unsaved state).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import bpy

from ..errors import SsnrbError
from . import bake_job, package_root, roles


def addon_preferences():
    addon = bpy.context.preferences.addons.get(package_root.name())
    return addon.preferences if addon is not None else None


def trainer_python() -> str:
    """Preferences first, else the interpreter running Blender (checked for torch later)."""
    preferences = addon_preferences()
    path = getattr(preferences, "trainer_python", "") if preferences is not None else ""
    return bpy.path.abspath(path) if path else sys.executable


def trainer_venv() -> Path:
    """Where Set up trainer puts its venv: the extension's user data (kept across updates),
    or Blender's user data folder when the add-on runs from a plain checkout."""
    try:
        data = bpy.utils.extension_path_user(package_root.name(), path="trainer", create=True)
    except ValueError:  # not installed as an extension (bl_ext.*)
        data = bpy.utils.user_resource("DATAFILES", path="ssnrb/trainer", create=True)
    return Path(data) / "venv"


def blender_binary() -> str | None:
    """The blender executable for the export child; None in the bpy module (use python -m ssnrb)."""
    return bpy.app.binary_path or None


def export_arguments(scene) -> list[str]:
    """The export child's flags; the test frames' 1024-spp references only with Test References on, as
    nothing in the Bake reads them (they are for scoring against Cycles afterwards)."""
    s = scene.ssnrb
    args = ["--preset", s.preset.lower(), "--seed", str(s.seed), "--texture-scale", str(s.texture_scale)]
    if not s.bake_references:
        args += ["--reference-spp", "0"]
    for flag, value in (("--frames", s.frames), ("--res", s.resolution), ("--spp", s.spp)):
        if value:
            args += [flag, str(value)]
    return args


def train_arguments(scene) -> list[str]:
    s = scene.ssnrb
    budget = ["--minutes", str(s.minutes)] if s.use_minutes else ["--steps", str(s.steps)]
    return ["--method", s.method, "--size", s.model_size, *budget, "--device", s.device, "--seed", str(s.seed)]


def bake_folders(scene, out: str | None = None) -> tuple[Path, Path]:
    base = Path(bpy.path.abspath(out or scene.ssnrb.output_dir))
    if not str(base).strip() or str(base) == ".":
        raise SsnrbError("set an output folder for the bake (SSNRB > Dataset > Output)")
    return base / "dataset", base / "run"


def plan_scene_bake(scene, out: str | None = None, announce=None) -> bake_job.BakeJob:
    """Check the scene, then save the scratch copy the children will read.

    `announce(line)` hears which glass role Auto found by material, as export would say it.
    """
    found = roles.gather_roles(scene)  # scene errors now, not in a child's log
    found_line = roles.found_glass_line(found)
    if announce is not None and found_line:
        announce(found_line)
    dataset, run = bake_folders(scene, out)
    run.mkdir(parents=True, exist_ok=True)
    scratch_dir = Path(tempfile.mkdtemp(prefix="ssnrb-bake-", dir=run))
    copy = scratch_dir / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(copy), copy=True, compress=False)
    return bake_job.plan_bake(str(copy), str(dataset), str(run), export_arguments(scene), train_arguments(scene),
                              trainer_python(), blender_binary())
