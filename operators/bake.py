import bpy

from ..errors import SsnrbError
from .reporting import reports_errors

# Running bakes by scene name: the Cancel button and Esc reach the modal through it.
RUNNING: dict[str, object] = {}


def _show(context, status):
    job = context.window_manager.ssnrb_job
    job.running = status.state == "running"
    job.phase, job.progress, job.log_path = status.phase, status.fraction, status.log_path
    job.message = status.one_line() if status.state == "running" else status.message.splitlines()[0]
    if context.workspace is not None:
        context.workspace.status_text_set(f"SSNRB {status.one_line()}" if job.running else None)
    if context.area is not None:
        context.area.tag_redraw()


class SSNRB_OT_bake(bpy.types.Operator):
    """Export the dataset (frames already done are skipped), then train in a child process"""

    bl_idname = "ssnrb.bake"
    bl_label = "Bake"
    bl_options = {"REGISTER"}

    _timer = None
    _job = None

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
        job.start()
        status = job.wait()
        _show(context, status)
        return self._finish(status)

    @reports_errors
    def invoke(self, context, event):
        if context.scene.name in RUNNING:
            self.report({"WARNING"}, "a bake of this scene is already running")
            return {"CANCELLED"}
        self._job = self._plan(context)
        if self._job is None:
            return {"CANCELLED"}
        self._job.start()
        RUNNING[context.scene.name] = self._job
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def modal(self, context, event):
        try:
            if event.type == "ESC" or RUNNING.get(context.scene.name) is None:
                status = self._job.cancel()
            elif event.type == "TIMER":
                status = self._job.poll()
            else:
                return {"PASS_THROUGH"}
            _show(context, status)
        except Exception:  # stop the children and the timer, then reports_errors tells the artist
            self._job.cancel()
            self._stop_modal(context)
            raise
        if status.state == "running":
            return {"PASS_THROUGH"}
        self._stop_modal(context)
        return self._finish(status)

    def _stop_modal(self, context):
        context.window_manager.event_timer_remove(self._timer)
        RUNNING.pop(context.scene.name, None)

    def _finish(self, status):
        if status.state == "done":
            self.report({"INFO"}, status.message)
            return {"FINISHED"}
        self.report({"ERROR"} if status.state == "failed" else {"WARNING"}, status.message)
        return {"CANCELLED"}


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
