"""The one list of Blender classes; unregister is its exact mirror."""

import bpy

from . import properties, viewport_ranges
from ..operators import CLASSES as OPERATOR_CLASSES
from ..panels import CLASSES as PANEL_CLASSES

CLASSES = properties.CLASSES + OPERATOR_CLASSES + PANEL_CLASSES


def register():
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


def ensure_registered():
    """For scripts and `python -m ssnrb`: register unless the installed extension already did."""
    if not hasattr(bpy.types.Object, "ssnrb"):
        register()
