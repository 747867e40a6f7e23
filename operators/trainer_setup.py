import bpy

from ..errors import SsnrbError
from ..ssnrb_addon.trainer_setup import RUNNING
from .child_job import ChildJobOperator
from .reporting import reports_errors


class SSNRB_OT_setup_trainer(ChildJobOperator, bpy.types.Operator):
    """Create a Python environment with torch for training (downloads the pinned packages from PyPI)"""

    bl_idname = "ssnrb.setup_trainer"
    bl_label = "Set up trainer"
    bl_options = {"REGISTER"}

    running = RUNNING

    def _key(self, context):
        return "setup"

    def _show(self, context, status):
        """The status bar, and a redraw so the preferences' progress line follows."""
        line = f"Setting up trainer: {status.one_line()}" if status.state == "running" else None
        if context.workspace is not None:
            context.workspace.status_text_set(line)
        for window in context.window_manager.windows:
            for area in window.screen.areas if window.screen is not None else ():
                area.tag_redraw()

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

    def _finish(self, status):
        from ..ssnrb_addon.bake import addon_preferences
        from ..ssnrb_addon.trainer_setup import venv_python

        if status.state == "done":
            addon_preferences().trainer_python = str(venv_python(self._job.venv))
        return super()._finish(status)

    @reports_errors
    def execute(self, context):
        """Headless (and scripts): run the setup to the end."""
        self._job = self._plan()
        return self._run_to_the_end(context, self._job)

    @reports_errors
    def invoke(self, context, event):
        if "setup" in RUNNING:
            self.report({"WARNING"}, "the trainer is already being set up")
            return {"CANCELLED"}
        return self._start_modal(context, self._plan())
