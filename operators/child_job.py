"""The modal both long operators share: child processes polled on a timer, Esc cancels, one line at the end.

A subclass names where its running job is kept (``running`` and ``_key``: the Cancel button and
the panels read it there), how to show a status (``_show``) and what the outcome means
(``_finish``, by default one report line); Bake and Set up trainer differ only in those.
"""

from .reporting import reports_errors


class ChildJobOperator:
    running: dict = {}
    _timer = None
    _job = None

    def _key(self, context) -> str:
        raise NotImplementedError

    def _show(self, context, status) -> None:
        raise NotImplementedError

    def _finish(self, status) -> set:
        """The outcome as one report line: done (INFO), failed (ERROR) or cancelled (WARNING)."""
        if status.state == "done":
            self.report({"INFO"}, status.message)
            return {"FINISHED"}
        self.report({"ERROR"} if status.state == "failed" else {"WARNING"}, status.message)
        return {"CANCELLED"}

    def _run_to_the_end(self, context, job) -> set:
        """Headless (and scripts): no event loop, so wait for the children here."""
        self.running[self._key(context)] = job
        job.start()
        try:
            status = job.wait()
        finally:
            self.running.pop(self._key(context), None)
        self._show(context, status)
        return self._finish(status)

    def _start_modal(self, context, job) -> set:
        self._job = job
        job.start()
        self.running[self._key(context)] = job
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def modal(self, context, event):
        try:
            if event.type == "ESC" or self.running.get(self._key(context)) is None:  # Esc or a Cancel button
                status = self._job.cancel()
            elif event.type == "TIMER":
                status = self._job.poll()
            else:
                return {"PASS_THROUGH"}
            self._show(context, status)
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
        self.running.pop(self._key(context), None)
