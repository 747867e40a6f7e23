import bpy

from ..errors import SsnrbError
from .reporting import reports_errors


class SSNRB_OT_export_dataset(bpy.types.Operator):
    """Render the SSNRB dataset of this scene with Cycles (frames already done are skipped)"""

    bl_idname = "ssnrb.export_dataset"
    bl_label = "Export Dataset"
    bl_options = {"REGISTER"}

    @reports_errors
    def execute(self, context):
        from ..ssnrb_addon.dataset_export import export_scene, settings_from_scene

        window_manager = context.window_manager
        settings = settings_from_scene(context.scene)

        def progress(done, total, timings=None):
            window_manager.progress_update(done / max(total, 1))

        window_manager.progress_begin(0.0, 1.0)
        try:
            summary = export_scene(context.scene, settings, progress=progress,
                                   announce=lambda line: self.report({"INFO"}, line))
        except SsnrbError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        finally:
            window_manager.progress_end()
        self.report({"INFO"}, summary.one_line())
        return {"FINISHED"}
