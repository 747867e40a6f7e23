import bpy

from ..errors import SsnrbError
from .child_job import ChildJobOperator
from .reporting import reports_errors

# Running bakes by scene name: the Cancel button and Esc reach the modal through it.
RUNNING: dict[str, object] = {}


def _show(context, status):
    job = context.window_manager.ssnrb_job
    job.running = status.state == "running"
    job.phase, job.progress, job.log_path = status.phase, status.fraction, status.log_path
    job.message = status.one_line() if status.state == "running" else status.message.splitlines()[0]
    if status.state == "done":
        _show_bake_report(context, job)
    if context.workspace is not None:
        context.workspace.status_text_set(f"SSNRB {status.one_line()}" if job.running else None)
    if context.area is not None:
        context.area.tag_redraw()


def _show_bake_report(context, job):
    """The gate's candidates in the panel and the shipped one's error as the image SSNRB Bake Error."""
    from ..ssnrb_addon.bake import bake_folders
    from ..ssnrb_addon.bake_report import load_error_image, report_lines

    _, run = bake_folders(context.scene)
    job.bake_report = "\n".join(report_lines(run))
    load_error_image(run)


class SSNRB_OT_bake(ChildJobOperator, bpy.types.Operator):
    """Export the dataset (frames already done are skipped), then train in a child process"""

    bl_idname = "ssnrb.bake"
    bl_label = "Bake"
    bl_options = {"REGISTER"}

    running = RUNNING

    def _key(self, context):
        return context.scene.name

    def _show(self, context, status):
        _show(context, status)

    def _plan(self, context):
        from ..ssnrb_addon.bake import plan_scene_bake

        try:
            return plan_scene_bake(context.scene, announce=lambda line: self.report({"INFO"}, line))
        except SsnrbError as error:
            self.report({"ERROR"}, str(error))
            return None

    @reports_errors
    def execute(self, context):
        """Headless (and scripts): run the bake to the end."""
        job = self._plan(context)
        if job is None:
            return {"CANCELLED"}
        return self._run_to_the_end(context, job)

    @reports_errors
    def invoke(self, context, event):
        if context.scene.name in RUNNING:
            self.report({"WARNING"}, "a bake of this scene is already running")
            return {"CANCELLED"}
        job = self._plan(context)
        if job is None:
            return {"CANCELLED"}
        return self._start_modal(context, job)


class SSNRB_OT_cancel_bake(bpy.types.Operator):
    """Stop the running bake cleanly; Bake again to resume"""

    bl_idname = "ssnrb.cancel_bake"
    bl_label = "Cancel Bake"

    @classmethod
    def poll(cls, context):
        return context.scene.name in RUNNING

    @reports_errors
    def execute(self, context):
        job = RUNNING.pop(context.scene.name, None)
        if job is not None:
            _show(context, job.cancel())
        return {"FINISHED"}
