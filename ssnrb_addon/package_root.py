"""The package the add-on runs as, passed in by the root's ``register`` (the core never imports its root).

From a checkout the package is ``ssnrb``; installed as an extension it is ``bl_ext.<repo>.ssnrb``,
which names its preferences and its user-data folder. Until the root registers (scripts and tests
that drive the core directly) the checkout's values hold. No bpy here: bake_job reads the folder.
"""

from __future__ import annotations

from pathlib import Path

_root = {"name": "ssnrb", "folder": Path(__file__).parent.parent}  # not resolved: a link named ssnrb counts


def set_root(name: str, folder: Path) -> None:
    _root["name"], _root["folder"] = name, Path(folder)


def name() -> str:
    """The package's import name: the add-on's key in Blender's preferences and extension paths."""
    return _root["name"]


def folder() -> Path:
    """The package's folder (the one named ``ssnrb``)."""
    return _root["folder"]
