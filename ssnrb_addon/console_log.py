"""Blender's console chatter ("Fra: ...", "Saved: ...") kept in a log file instead of the terminal.

Blender writes from C straight to file descriptors 1 and 2, so redirecting Python's sys.stdout is not
enough: the descriptors themselves point at the log while Blender works. Operator reports ("Info: ...",
"Error: ...") go through Python's sys.stdout, which points at the log too; sys.stderr points meanwhile
at a duplicate of the original descriptor 2, so progress bars (tqdm writes to sys.stderr) and warnings
still reach the terminal. Everything is put back afterwards, also on errors.
"""

from __future__ import annotations

import ctypes
import io
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from ..errors import SsnrbError


def _flush_c_streams() -> None:
    """Write out what C's stdio still buffers (Blender's printf) before a descriptor changes target."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library of that name (Windows): nothing to flush
        pass


def _real_stream(stream, fd: int) -> bool:
    """Whether `stream` writes to descriptor `fd` itself (not a test's capture buffer, not None)."""
    try:
        return stream is not None and stream.fileno() == fd
    except (AttributeError, ValueError, io.UnsupportedOperation):
        return False


def _terminal_stream(stream, fd: int):
    """A text stream on a duplicate of `fd` (taken before `fd` is redirected), line-buffered like a tty."""
    return open(os.dup(fd), "w", buffering=1, encoding=getattr(stream, "encoding", None) or "utf-8",
                errors="replace", closefd=True)


@contextmanager
def blender_output_to(log_path: os.PathLike | str, title: str):
    """Inside the block, descriptors 1 and 2 and sys.stdout append to `log_path`; sys.stderr stays."""
    log_path = Path(log_path)
    stdout, stderr = sys.stdout, sys.stderr
    _flush(stdout, stderr)
    with open(log_path, "ab") as log:
        log.write(f"\n--- {title} ({time.strftime('%Y-%m-%d %H:%M:%S')}, process {os.getpid()}) ---\n".encode())
        log.flush()
        saved = {fd: os.dup(fd) for fd in (1, 2)}
        terminal = _terminal_stream(stderr, 2) if _real_stream(stderr, 2) else None
        log_stream = open(os.dup(log.fileno()), "w", buffering=1, encoding="utf-8", errors="replace")
        try:
            for fd in saved:
                os.dup2(log.fileno(), fd)
            sys.stdout = log_stream
            if terminal is not None:
                sys.stderr = terminal
            yield log_path
        finally:
            _flush(log_stream, terminal)
            sys.stdout, sys.stderr = stdout, stderr
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            log_stream.close()
            if terminal is not None:
                terminal.close()


def _flush(*streams) -> None:
    for stream in streams:
        if stream is not None:
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed or broken stream has nothing left to write
                pass
    _flush_c_streams()


@contextmanager
def errors_name_the_log(log_path: os.PathLike | str, what: str):
    """An error inside the block says where Blender's output went (bpy reports a failed render as RuntimeError)."""
    try:
        yield
    except SsnrbError as error:
        raise SsnrbError(f"{error} (Blender's output: {log_path})") from error
    except RuntimeError as error:
        raise SsnrbError(f"{what} failed: {str(error).strip()} (Blender's output: {log_path})") from error
    except Exception as error:  # a bug: keep its traceback, with the log's name under it
        error.add_note(f"Blender's output: {log_path}")
        raise


@contextmanager
def blender_output_kept_on_failure(title: str):
    """Blender's output into a temporary log that is removed when the block succeeds and named when it fails."""
    handle, log_path = tempfile.mkstemp(prefix="ssnrb-", suffix=".log")
    os.close(handle)
    with errors_name_the_log(log_path, title), blender_output_to(log_path, title):
        yield log_path
    os.unlink(log_path)
