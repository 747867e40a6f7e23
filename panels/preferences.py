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
        from ..ssnrb_addon.trainer_setup import RUNNING

        layout = self.layout
        layout.prop(self, "trainer_python")
        layout.label(text="Training runs in a child process; its Python needs torch, safetensors, OpenEXR and onnx.")
        row = layout.row()
        job = RUNNING.get("setup")
        if job is not None:
            row.label(text=f"Setting up trainer: {job.status.one_line()} (Esc cancels)", icon="TIME")
        else:
            row.operator("ssnrb.setup_trainer", text="Set up trainer", icon="CONSOLE")
            row.label(text="a new Python with torch in the add-on's data folder (downloads ~1 GB from PyPI)")
