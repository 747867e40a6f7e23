"""Render Animation with SSNRB: the scene's frame range through the preview, one frame per timer tick."""

import bpy

from ..errors import SsnrbError
from .reporting import reports_errors


class SSNRB_OT_render_animation(bpy.types.Operator):
    """Render the scene's frame range as the Preview shows it, into the SSNRB render folder (finished frames are
    skipped, so a stopped render resumes); Esc stops after the current frame"""

    bl_idname = "ssnrb.render_animation"
    bl_label = "Render Animation with SSNRB"

    _job = None
    _timer = None

    def _start(self, context):
        from ..ssnrb_addon.bake import bake_folders
        from ..ssnrb_addon.render_animation import AnimationRender

        scene, settings = context.scene, context.scene.ssnrb
        _, run = bake_folders(scene)
        out = bpy.path.abspath(settings.render_output)
        if not out:
            raise SsnrbError("set the SSNRB render folder (Render Output in the Preview panel) first")
        return AnimationRender(scene, str(run), out, (scene.frame_start, scene.frame_end),
                               file_format=settings.render_format.lower(), compare=settings.preview_compare)

    def _done(self, context) -> set:
        report = self._job.finish()
        video = f", video {report['video']}" if report.get("video") else ""
        self.report({"INFO"}, f"SSNRB render: {len(report['rendered'])} frames rendered, {len(report['skipped'])} "
                              f"already there -> {report['out']}{video}")
        return {"FINISHED"}

    @reports_errors
    def execute(self, context):  # headless and scripts: every frame now
        try:
            self._job = self._start(context)
            while self._job.render_next() is not None:
                pass
        except SsnrbError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        return self._done(context)

    @reports_errors
    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        try:
            self._job = self._start(context)
        except SsnrbError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        manager = context.window_manager
        manager.progress_begin(0, self._job.total)
        self._timer = manager.event_timer_add(0.05, window=context.window)
        manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _stop(self, context):
        manager = context.window_manager
        manager.event_timer_remove(self._timer)
        manager.progress_end()
        context.workspace.status_text_set(None)

    @reports_errors
    def modal(self, context, event):
        job = self._job
        if event.type == "ESC":
            self._stop(context)
            self.report({"WARNING"}, f"SSNRB render stopped: {len(job.done) + len(job.skipped)} of {job.total} "
                                     f"frames in {job.out}; render again to resume")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            frame = job.render_next()
        except Exception:
            self._stop(context)
            raise
        if frame is None:
            self._stop(context)
            return self._done(context)
        finished = len(job.done) + len(job.skipped)
        context.window_manager.progress_update(finished)
        context.workspace.status_text_set(f"SSNRB render: frame {frame}, {finished}/{job.total} (Esc stops)")
        return {"RUNNING_MODAL"}
