"""A stand-in for Blender's UILayout (none exists headless) that records and checks what a panel draws.

Only bpy: the torch-free and Blender 4.5 scripts (tests/scripts/) use it outside pytest too.
"""

import bpy


class RecordedOperatorProperties:
    """What UILayout.operator returns: a property set on it must be one the operator has."""

    def __init__(self, idname, drawn):
        object.__setattr__(self, "_idname", idname)
        object.__setattr__(self, "_drawn", drawn)

    def __setattr__(self, name, value):
        module, operator = self._idname.split(".")
        properties = getattr(getattr(bpy.ops, module), operator).get_rna_type().properties
        assert name in properties, f"operator {self._idname} has no property {name!r}"
        self._drawn.append(("operator property", f"{self._idname}.{name}={value!r}"))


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
        return RecordedOperatorProperties(idname, self.drawn)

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
