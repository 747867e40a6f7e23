import bpy

from ..errors import SsnrbError
from .reporting import reports_errors


class SSNRB_OT_preview(bpy.types.Operator):
    """Render the camera view's G-buffers with EEVEE, run the trained network, composite the refraction"""

    bl_idname = "ssnrb.preview"
    bl_label = "Preview Refraction"

    @reports_errors
    def execute(self, context):
        from ..ssnrb_addon.bake import bake_folders
        from ..ssnrb_addon.preview import run_preview

        try:
            _, run = bake_folders(context.scene)
            settings = context.scene.ssnrb
            cycles = settings.preview_cycles_samples if settings.preview_mode == "CYCLES" else 0
            # Show: EEVEE shows EEVEE, so it is rendered then whatever Compare with EEVEE says
            compare = settings.preview_compare or settings.preview_mode == "EEVEE"
            result = run_preview(context.scene, str(run), compare=compare, cycles_spp=cycles)
        except SsnrbError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        context.window_manager.ssnrb_job.preview_timings = result.timing_text()
        self.report({"INFO"}, f"SSNRB preview: {result.timing_text()} (image 'SSNRB Preview')")
        return {"FINISHED"}
