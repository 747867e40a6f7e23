"""The core's part of registration: its property groups and the viewport's range drawing.

The root's ``register`` (the package's ``__init__.py``) calls ``register`` here first, passing the
package's import name and folder, then adds the operators and panels; the core never imports them.
"""

from pathlib import Path

import bpy

from . import package_root, properties, viewport_ranges

CLASSES = properties.CLASSES


def register(package: str, folder: Path):
    package_root.set_root(package, folder)
    for cls in CLASSES:
        if not cls.is_registered:  # the property groups may be here already (properties.ensure_attached)
            bpy.utils.register_class(cls)
    if not hasattr(bpy.types.Object, "ssnrb"):
        properties.attach()
    viewport_ranges.register()


def unregister():
    viewport_ranges.unregister()
    properties.detach()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
