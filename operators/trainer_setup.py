import bpy

from ..errors import SsnrbError
from ..ssnrb_addon.trainer_setup import PLANS, RUNNING
from .child_job import ChildJobOperator
from .reporting import reports_errors


class SSNRB_OT_setup_trainer(ChildJobOperator, bpy.types.Operator):
    """Make a Python environment with torch for training: first shows what it will download and how much,
    then downloads the packages, each checked against the add-on's trainer lock"""

    bl_idname = "ssnrb.setup_trainer"
    bl_label = "Set up trainer"
    bl_options = {"REGISTER"}

    download: bpy.props.BoolProperty(
        name="Download and install",
        description="Install what the plan shows (planned first where there is none); off: only find what "
                    "would be downloaded and its size",
        default=False, options={"SKIP_SAVE"})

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

    def _check(self):
        from ..ssnrb_addon.bake import addon_preferences

        if not bpy.app.online_access:
            raise SsnrbError("Blender's online access is off (Preferences > System > Network > Allow Online "
                             "Access): allow it to set up the trainer, or set Trainer Python to an interpreter "
                             "that has torch")
        if addon_preferences() is None:
            raise SsnrbError("the SSNRB add-on is not enabled; enable it in Preferences > Add-ons")

    def _planning(self):
        from ..ssnrb_addon.bake import trainer_venv
        from ..ssnrb_addon.trainer_setup import plan_trainer_download

        PLANS.pop("setup", None)
        return plan_trainer_download(trainer_venv())

    def _installing(self):
        from ..ssnrb_addon.trainer_setup import plan_trainer_install

        return plan_trainer_install(PLANS["setup"])

    def _finish(self, status):
        from ..ssnrb_addon.bake import addon_preferences
        from ..ssnrb_addon.trainer_setup import TrainerPlanning, venv_python

        if status.state == "done" and isinstance(self._job, TrainerPlanning):
            PLANS["setup"] = self._job.plan
            print(f"[ssnrb] {self._job.plan.headline()}", *self._job.plan.largest(), sep="\n  ")
            self.report({"INFO"}, f"{status.message}; press Download and install in the add-on's preferences")
            return {"FINISHED"}
        if status.state == "done":
            PLANS.pop("setup", None)
            addon_preferences().trainer_python = str(venv_python(self._job.venv))
        return super()._finish(status)

    @reports_errors
    def execute(self, context):
        """Headless (and scripts): plan, or with download=True plan where needed and install, to the end."""
        self._check()
        if "setup" not in PLANS or not self.download:
            self._job = self._planning()
            outcome = self._run_to_the_end(context, self._job)
            if not self.download or "setup" not in PLANS:
                return outcome
        self._job = self._installing()
        return self._run_to_the_end(context, self._job)

    @reports_errors
    def invoke(self, context, event):
        if "setup" in RUNNING:
            self.report({"WARNING"}, "the trainer is already being set up")
            return {"CANCELLED"}
        self._check()
        self._job = self._installing() if self.download and "setup" in PLANS else self._planning()
        return self._start_modal(context, self._job)


class SSNRB_OT_dismiss_trainer_plan(bpy.types.Operator):
    """Download nothing: forget the trainer download plan"""

    bl_idname = "ssnrb.dismiss_trainer_plan"
    bl_label = "Don't download"
    bl_options = {"REGISTER", "INTERNAL"}

    def execute(self, context):
        PLANS.pop("setup", None)
        for window in context.window_manager.windows:
            for area in window.screen.areas if window.screen is not None else ():
                area.tag_redraw()
        return {"FINISHED"}
