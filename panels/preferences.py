import bpy


class SSNRB_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = "ssnrb"  # the root's register() sets the package it runs as (bl_ext.<repo>.ssnrb installed)

    trainer_python: bpy.props.StringProperty(
        name="Trainer Python",
        subtype="FILE_PATH",
        description="Python interpreter with torch for the trainer child process; empty: Blender's own Python",
    )

    def draw(self, context):
        from ..ssnrb_addon.trainer_setup import PLANS, RUNNING, format_bytes

        layout = self.layout
        layout.prop(self, "trainer_python")
        layout.label(text="Training runs in a child process; its Python needs torch, safetensors, OpenEXR and onnx.")
        job, plan = RUNNING.get("setup"), PLANS.get("setup")
        if job is not None:
            layout.row().label(text=f"Setting up trainer: {job.status.one_line()} (Esc cancels)", icon="TIME")
        elif plan is not None:
            # what the download will be, before anything is downloaded
            box = layout.box()
            box.label(text=plan.headline(), icon="INFO" if plan.hash_checked else "ERROR")
            column = box.column(align=True)
            for line in plan.largest():
                column.label(text=line)
            row = box.row()
            install = row.operator("ssnrb.setup_trainer", text=f"Download and install ({format_bytes(plan.total_bytes)})",
                                   icon="IMPORT")
            install.download = True
            row.operator("ssnrb.dismiss_trainer_plan", text="Don't download", icon="CANCEL")
        else:
            row = layout.row()
            row.operator("ssnrb.setup_trainer", text="Set up trainer", icon="CONSOLE")
            row.label(text="a new Python with torch in the add-on's data folder; shows the download size first")
