import bpy

from ..errors import SsnrbError
from ..ssnrb_addon.trainer_setup import RUNNING
from .reporting import reports_errors


def _show(context, status):
    line = f"Setting up trainer: {status.one_line()}" if status.state == "running" else None
    if context.workspace is not None:
        context.workspace.status_text_set(line)
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            area.tag_redraw()


class SSNRB_OT_setup_trainer(bpy.types.Operator):
    """Create a Python environment with torch for training (downloads the pinned packages from PyPI)"""

    bl_idname = "ssnrb.setup_trainer"
    bl_label = "Set up trainer"
    bl_options = {"REGISTER"}

    _timer = None
    _job = None

    def _plan(self):
        from ..ssnrb_addon.bake import addon_preferences, trainer_venv
        from ..ssnrb_addon.trainer_setup import plan_trainer_setup

        if not bpy.app.online_access:
            raise SsnrbError("Blender's online access is off (Preferences > System > Network > Allow Online "
                             "Access): allow it to set up the trainer, or set Trainer Python to an interpreter "
                             "that has torch")
        if addon_preferences() is None:
            raise SsnrbError("the SSNRB add-on is not enabled; enable it in Preferences > Add-ons")
        return plan_trainer_setup(trainer_venv())

    def _finish(self, job, status):
        from ..ssnrb_addon.bake import addon_preferences
        from ..ssnrb_addon.trainer_setup import venv_python

        RUNNING.pop("setup", None)
        if status.state == "done":
            addon_preferences().trainer_python = str(venv_python(job.venv))
            self.report({"INFO"}, status.message)
            return {"FINISHED"}
        self.report({"ERROR"} if status.state == "failed" else {"WARNING"}, status.message)
        return {"CANCELLED"}

    @reports_errors
    def execute(self, context):
        """Headless (and scripts): run the setup to the end."""
        job = self._plan()
        RUNNING["setup"] = job
        job.start()
        return self._finish(job, job.wait())

    @reports_errors
    def invoke(self, context, event):
        if "setup" in RUNNING:
            self.report({"WARNING"}, "the trainer is already being set up")
            return {"CANCELLED"}
        self._job = self._plan()
        self._job.start()
        RUNNING["setup"] = self._job
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def modal(self, context, event):
        try:
            if event.type == "ESC":
                status = self._job.cancel()
            elif event.type == "TIMER":
                status = self._job.poll()
            else:
                return {"PASS_THROUGH"}
            _show(context, status)
        except Exception:  # stop the child and the timer, then reports_errors tells the artist
            self._job.cancel()
            context.window_manager.event_timer_remove(self._timer)
            RUNNING.pop("setup", None)
            raise
        if status.state == "running":
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        return self._finish(self._job, status)
