"""SSNRB: neural screen-space refraction baking for Blender.

The repository root is both the Blender extension and the Python package ``ssnrb``.
Nothing here imports bpy at module level, so ``import ssnrb.ml`` works in a Python
that has torch but no Blender (the trainer's child process, a GPU farm).

Registration lives here, where the package starts: the core (``ssnrb_addon``) registers its
property groups and hears the package's name and folder from ``register``; the UI
(``operators``, ``panels``) is added on top. The core never imports the UI or this file.
"""

__version__ = "0.1.0"

_cli_handle = None


def _cli(argv):
    """The ``blender -c ssnrb ...`` entry point; kept as a module attribute for tests."""
    from .cli import main

    return main(list(argv), inside_blender=True)


def classes() -> tuple:
    """Every Blender class the add-on registers, in order; unregister walks it backwards."""
    from .operators import CLASSES as OPERATOR_CLASSES
    from .panels import CLASSES as PANEL_CLASSES
    from .ssnrb_addon import registration

    return registration.CLASSES + OPERATOR_CLASSES + PANEL_CLASSES


def _register_classes():
    import bpy
    from pathlib import Path

    from .panels.preferences import SSNRB_AddonPreferences
    from .ssnrb_addon import registration

    if not SSNRB_AddonPreferences.is_registered:
        SSNRB_AddonPreferences.bl_idname = __package__  # 'ssnrb' from a checkout, 'bl_ext.<repo>.ssnrb' installed
    registration.register(package=__package__, folder=Path(__file__).parent)
    for cls in classes():
        if not cls.is_registered:  # the core's property groups are here already
            bpy.utils.register_class(cls)


def ensure_registered():
    """For scripts and `python -m ssnrb`: register unless the installed extension already did.

    After a scene builder attached this package's property groups alone (properties.ensure_attached),
    the operators and panels are added; another copy's properties (the installed extension's) are left be.
    """
    import bpy

    from .ssnrb_addon.properties import SSNRB_ObjectSettings

    if not hasattr(bpy.types.Object, "ssnrb") or SSNRB_ObjectSettings.is_registered:
        _register_classes()


def register():
    import bpy

    _register_classes()
    global _cli_handle
    _cli_handle = bpy.utils.register_cli_command("ssnrb", _cli)


def unregister():
    import bpy

    from .ssnrb_addon import registration

    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    core = set(registration.CLASSES)
    for cls in reversed(classes()):
        if cls not in core:
            bpy.utils.unregister_class(cls)
    registration.unregister()
