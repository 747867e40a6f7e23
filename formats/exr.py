"""Float EXR files by channel name (OpenEXR, no bpy), with errors that name the file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import SsnrbError


def read_exr(path: os.PathLike | str, channels: list[str] | None = None) -> dict[str, np.ndarray]:
    """All channels of every part, as HxW float32 arrays, row 0 at the top."""
    import OpenEXR

    path = Path(path)
    listed = channel_names(path)
    try:
        # OpenEXR drops the channels whose pixels it cannot read (with only a printed warning).
        with OpenEXR.File(str(path), separate_channels=True) as handle:
            found = {name: channel.pixels for part in handle.parts for name, channel in part.channels.items()}
        if listed - set(found):
            raise SsnrbError(f"{path}: truncated or damaged EXR (its header lists {len(listed)} channels, "
                             f"{len(listed) - len(found)} cannot be read); delete the frame folder and re-run "
                             f"the export")
        found = {name: np.asarray(pixels, dtype=np.float32) for name, pixels in found.items()
                 if channels is None or name in channels}
    except SsnrbError:
        raise
    except Exception as error:  # OpenEXR raises RuntimeError/OSError/ValueError depending on the damage
        raise SsnrbError(f"{path}: unreadable EXR ({error}); delete the frame folder and re-run the export")
    if channels is not None:
        missing = [c for c in channels if c not in found]
        if missing:
            raise SsnrbError(f"{path}: missing channel(s) {', '.join(missing[:6])}"
                             f"{' ...' if len(missing) > 6 else ''}; it was written by another exporter version")
    return found


def channel_names(path: os.PathLike | str) -> set[str]:
    """The channel names an EXR's header lists (every part), without reading its pixels."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise SsnrbError(f"{path}: file not found (was the export interrupted? re-run it to finish)")
    try:
        with OpenEXR.File(str(path), header_only=True) as handle:
            return {channel.name for part in handle.parts for channel in part.header.get("channels", [])}
    except Exception as error:  # OpenEXR raises RuntimeError/OSError/ValueError depending on the damage
        raise SsnrbError(f"{path}: unreadable EXR ({error}); delete the frame folder and re-run the export")


def write_exr(path: os.PathLike | str, channels: dict[str, np.ndarray], full_precision=lambda name: True,
              compression: str = "ZIP") -> None:
    """Write HxW channels atomically (temp file in the same folder, then rename)."""
    import OpenEXR

    path = Path(path)
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    shapes = {np.shape(a) for a in channels.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"all channels must share one HxW shape, got {sorted(shapes)}")
    data = {name: np.ascontiguousarray(a, dtype=np.float32 if full_precision(name) else np.float16)
            for name, a in channels.items()}
    header = {"compression": getattr(OpenEXR, f"{compression}_COMPRESSION"), "type": OpenEXR.scanlineimage}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.exr", dir=path.parent)
    os.close(fd)
    from .contract import readable_by_others

    readable_by_others(tmp)
    try:
        with OpenEXR.File(header, data) as handle:
            handle.write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
