"""Opening a .blend for the command line: read-only (never saved back), the extension's properties attached."""

from __future__ import annotations

from pathlib import Path

from ..errors import SsnrbError


def open_scene(path: str | None, inside_blender: bool):
    """Load the .blend (never saved back); inside Blender without a path, use the open file."""
    import bpy

    from .properties import ensure_attached

    ensure_attached()
    if path is None:
        if not inside_blender:
            raise SsnrbError("give the .blend to export: python -m ssnrb export SCENE.blend --out DIR")
        return bpy.context.scene, bpy.data.filepath or None
    blend = Path(path)
    if not blend.is_file():
        raise SsnrbError(f"scene file {blend} not found")
    if blend.suffix != ".blend":
        raise SsnrbError(f"scene file {blend} is not a .blend file")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()), load_ui=False)
    except RuntimeError as error:
        raise SsnrbError(f"Blender could not open {blend}: {error}")
    return bpy.context.scene, str(blend.resolve())
