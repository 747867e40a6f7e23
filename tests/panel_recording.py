"""A stand-in for Blender's UILayout (none exists headless) that records and checks what a panel draws.

Only bpy: the torch-free and Blender 4.5 scripts (tests/scripts/) use it outside pytest too.
"""

import bpy


class RecordingLayout:
    """Stands in for UILayout (none exists headless); checks every name a panel draws."""

    def __init__(self, drawn):
        self.drawn = drawn
        self.enabled = True
        self.active = True

    def prop(self, data, name, **options):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.drawn.append(("prop", name))

    def operator(self, idname, **options):
        module, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, module), name), f"operator {idname} is not registered"
        self.drawn.append(("operator", idname))

    def label(self, text="", **options):
        self.drawn.append(("label", text))

    def progress(self, factor=0.0, text="", **options):
        assert 0.0 <= factor <= 1.0
        self.drawn.append(("progress", text))

    def _child(self, *args, **options):
        return RecordingLayout(self.drawn)

    row = column = box = split = _child


class Context:
    def __init__(self, obj):
        self.scene = bpy.context.scene
        self.object = obj
        self.window_manager = bpy.context.window_manager
