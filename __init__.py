"""SSNRB: neural screen-space refraction baking for Blender.

The repository root is both the Blender extension and the Python package ``ssnrb``.
Nothing here imports bpy at module level, so ``import ssnrb.ml`` works in a Python
that has torch but no Blender (the trainer's child process, a GPU farm).
"""

__version__ = "0.1.0"

_cli_handle = None


def _cli(argv):
    """The ``blender -c ssnrb ...`` entry point; kept as a module attribute for tests."""
    from .cli import main

    return main(list(argv), inside_blender=True)


def register():
    import bpy

    from .ssnrb_addon import registration

    registration.register()
    global _cli_handle
    _cli_handle = bpy.utils.register_cli_command("ssnrb", _cli)


def unregister():
    import bpy

    from .ssnrb_addon import registration

    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    registration.unregister()
