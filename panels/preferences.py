import bpy

from .. import __package__ as ROOT_PACKAGE


class SSNRB_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    trainer_python: bpy.props.StringProperty(
        name="Trainer Python",
        subtype="FILE_PATH",
        description="Python interpreter with torch for the trainer child process; empty: Blender's own Python",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "trainer_python")
        layout.label(text="Training runs in a child process; its Python needs torch, safetensors, OpenEXR and onnx.")
