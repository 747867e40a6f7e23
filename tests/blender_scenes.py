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
