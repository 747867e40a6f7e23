"""What an operator shows when it fails: a known problem's message, or for a bug the log that holds its traceback.

A raw traceback means nothing to an artist and Blender's console may be hidden: an
unexpected exception is written, with its traceback, to ``logs/errors.log`` in the
scene's SSNRB output folder (the system temp folder when that is unset or unwritable),
and the UI reports its type, message and that log's path.
"""

from __future__ import annotations

import functools
import tempfile
import time
import traceback
from pathlib import Path

import bpy

from ..errors import SsnrbError

ERROR_LOG_NAME = "errors.log"


def _log_folders(context) -> list[Path]:
    folders = []
    output = getattr(getattr(getattr(context, "scene", None), "ssnrb", None), "output_dir", "")
    if output:
        folders.append(Path(bpy.path.abspath(output)) / "logs")
    return folders + [Path(tempfile.gettempdir()) / "ssnrb-logs"]


def write_error_log(context, operator_name: str, error: BaseException) -> Path | None:
    """Append the traceback of ``error`` to the first writable error log; -> its path (None if none is)."""
    text = (f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} {operator_name}\n"
            + "".join(traceback.format_exception(type(error), error, error.__traceback__)))
    for folder in _log_folders(context):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with open(folder / ERROR_LOG_NAME, "a", encoding="utf-8") as handle:
                handle.write(text)
            return folder / ERROR_LOG_NAME
        except OSError:
            continue
    return None


def report_unexpected(operator, context, error: BaseException) -> set:
    path = write_error_log(context, operator.bl_idname, error)
    where = f"; details in {path}" if path is not None else ""
    operator.report({"ERROR"}, f"SSNRB {operator.bl_label} failed unexpectedly ({type(error).__name__}: "
                               f"{str(error)[:300]}){where}")
    return {"CANCELLED"}


def _reported(operator, context, call):
    try:
        return call()
    except SsnrbError as error:
        operator.report({"ERROR"}, str(error))
        return {"CANCELLED"}
    except Exception as error:  # noqa: BLE001  (the whole point: no raw traceback reaches the artist)
        return report_unexpected(operator, context, error)


def reports_errors(method):
    """Wrap execute (self, context) or invoke/modal (self, context, event): SsnrbError -> its message,
    anything else -> report_unexpected. Blender checks the argument count, so the wrapper keeps it."""
    if method.__code__.co_argcount == 3:
        @functools.wraps(method)
        def with_event(self, context, event):
            return _reported(self, context, lambda: method(self, context, event))
        return with_event

    @functools.wraps(method)
    def without_event(self, context):
        return _reported(self, context, lambda: method(self, context))
    return without_event
