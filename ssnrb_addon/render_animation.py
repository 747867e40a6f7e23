"""Render Animation with SSNRB: the scene's frame range through the preview's path, one image per frame.

Each frame is the image Preview Refraction shows at that frame (preview.run_preview), written atomically
as OUT/ssnrb_FFFF.png (display-mapped) or .exr (linear); a frame whose file exists is skipped, so an
interrupted render resumes where it stopped. With ``cycles_spp`` every frame is also rendered with
Cycles and the linear frames are kept under OUT/linear/, from which ``flicker`` measures, along the
camera path, how much SSNRB's (and EEVEE's) frame-to-frame change departs from Cycles'. Where Blender
has FFmpeg the sequence also becomes OUT/ssnrb.mp4. The CLI (commands.run_render_command) loops over the
frames; the operator renders one per timer tick, so it can show progress and stop on Esc.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SsnrbError

FORMATS = ("png", "exr")
VIDEO_NAME = "ssnrb.mp4"
FLICKER_NAME = "flicker.json"


def display(linear: np.ndarray) -> np.ndarray:
    """What the PNG frames hold: Reinhard then the sRGB curve (ml/image/display.py's transform, in numpy)."""
    x = np.maximum(np.asarray(linear, np.float64), 0.0)
    x = x / (1.0 + x)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def parse_frames(text: str | None, scene) -> tuple[int, int]:
    """'A-B' (or one frame 'A'), default the scene's frame range; a bad or empty range is refused."""
    if not text:
        return scene.frame_start, scene.frame_end
    try:
        first, _, last = text.partition("-")
        frames = int(first), int(last or first)
    except ValueError:
        raise SsnrbError(f"--frames {text!r}: expected A-B (e.g. 1-48) or one frame number")
    if frames[1] < frames[0]:
        raise SsnrbError(f"--frames {text!r}: the last frame comes before the first")
    return frames


@dataclass
class AnimationRender:
    """One render of a frame range into ``out``; ``render_next`` does one frame, ``finish`` the rest."""

    scene: object
    run_dir: str
    out: Path
    frames: tuple[int, int]
    file_format: str = "png"
    cycles_spp: int = 0
    compare: bool = False
    samples: int = 0
    video: bool = True
    done: list = field(default_factory=list)
    skipped: list = field(default_factory=list)

    def __post_init__(self):
        if self.file_format not in FORMATS:
            raise SsnrbError(f"unknown frame format {self.file_format!r}; choose one of {', '.join(FORMATS)}")
        self.out = Path(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.pending = [f for f in range(self.frames[0], self.frames[1] + 1) if not self._finished(f)]
        self.skipped = [f for f in range(self.frames[0], self.frames[1] + 1) if f not in self.pending]
        self.total = self.frames[1] - self.frames[0] + 1

    def frame_path(self, frame: int) -> Path:
        return self.out / f"ssnrb_{frame:04d}.{self.file_format}"

    def linear_path(self, kind: str, frame: int) -> Path:
        return self.out / "linear" / f"{kind}_{frame:04d}.exr"

    def _finished(self, frame: int) -> bool:
        if not self.frame_path(frame).is_file():
            return False
        return not self.cycles_spp or self.linear_path("cycles", frame).is_file()

    def render_next(self) -> int | None:
        """Render the next pending frame; -> its number, or None when every frame is there."""
        from ..formats.exr import write_exr
        from ..formats.png import write_png
        from .preview import run_preview

        if not self.pending:
            return None
        frame = self.pending.pop(0)
        self.scene.frame_set(frame)
        result = run_preview(self.scene, self.run_dir, to_images=False, cycles_spp=self.cycles_spp,
                             compare=self.compare, samples=self.samples)
        rgb = lambda image: {c: image[..., i] for i, c in enumerate("RGB")}  # noqa: E731
        if self.cycles_spp:
            (self.out / "linear").mkdir(exist_ok=True)
            write_exr(self.linear_path("ssnrb", frame), rgb(result.composite))
            if result.eevee is not None:
                write_exr(self.linear_path("eevee", frame), rgb(result.eevee))
            write_exr(self.linear_path("cycles", frame), rgb(result.cycles))
        if self.file_format == "exr":
            write_exr(self.frame_path(frame), rgb(result.composite))
        else:
            write_png(self.frame_path(frame), display(result.composite))
        self.done.append(frame)
        return frame

    def finish(self) -> dict:
        """The flicker report (with Cycles frames) and the video (PNG frames, where Blender has FFmpeg)."""
        report = {"frames": list(self.frames), "rendered": self.done, "skipped": self.skipped,
                  "out": str(self.out)}
        if self.cycles_spp:
            report["flicker"] = flicker(self.out, self.frames)
            from ..formats import contract

            contract.atomic_write_json(self.out / FLICKER_NAME, report["flicker"])
        if self.video and self.file_format == "png":
            report["video"] = write_video(self.scene, self.out, self.frames)
        return report


def flicker(out: Path, frames: tuple[int, int]) -> dict:
    """Along the camera path: mean |Δ image − Δ Cycles| over consecutive frames (display images), for SSNRB
    and EEVEE at its best, beside the mean |Δ Cycles| itself (how much the true image moves)."""
    from ..formats.exr import read_exr

    def load(kind, frame):
        path = Path(out) / "linear" / f"{kind}_{frame:04d}.exr"
        if not path.is_file():
            return None
        channels = read_exr(path)
        return display(np.stack([channels[c] for c in "RGB"], axis=-1))

    kinds = ("ssnrb", "eevee", "cycles")
    previous = {kind: load(kind, frames[0]) for kind in kinds}
    sums = {kind: [] for kind in kinds}
    for frame in range(frames[0] + 1, frames[1] + 1):
        current = {kind: load(kind, frame) for kind in kinds}
        if current["cycles"] is None or previous["cycles"] is None:
            previous = current
            continue
        truth = current["cycles"] - previous["cycles"]
        sums["cycles"].append(float(np.abs(truth).mean()))
        for kind in ("ssnrb", "eevee"):
            if current[kind] is not None and previous[kind] is not None:
                sums[kind].append(float(np.abs(current[kind] - previous[kind] - truth).mean()))
        previous = current
    return {"pairs": len(sums["cycles"]), "cycles_change": _mean(sums["cycles"]),
            "ssnrb_vs_cycles": _mean(sums["ssnrb"]), "eevee_vs_cycles": _mean(sums["eevee"])}


def _mean(values):
    return float(np.mean(values)) if values else None


def write_video(scene, out: Path, frames: tuple[int, int]) -> str | None:
    """OUT/ssnrb.mp4 (H.264) from the PNG frames through a scratch scene's sequencer; None without FFmpeg."""
    import bpy

    if not bpy.app.build_options.codec_ffmpeg:
        return None
    files = [f"ssnrb_{frame:04d}.png" for frame in range(frames[0], frames[1] + 1)]
    if not all((Path(out) / name).is_file() for name in files):
        return None
    from .blender_compat import set_video_output

    movie = bpy.data.scenes.new("ssnrb_video")
    try:
        movie.render.fps, movie.render.fps_base = scene.render.fps, scene.render.fps_base
        editor = movie.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences  # 5.0 renamed them
        strip = strips.new_image("frames", str(Path(out) / files[0]), 1, 1)
        for name in files[1:]:
            strip.elements.append(name)
        first = bpy.data.images.load(str(Path(out) / files[0]))
        movie.render.resolution_x, movie.render.resolution_y = first.size
        bpy.data.images.remove(first)
        movie.render.resolution_percentage = 100
        movie.frame_start, movie.frame_end = 1, len(files)
        set_video_output(movie.render)
        # Blender names a movie after its frame range (and the version decides how): render to a scratch
        # stem, then move what it wrote into place
        stem = Path(out) / "ssnrb_video_partial_"
        movie.render.filepath = str(stem)
        bpy.ops.render.render(animation=True, scene=movie.name)
    finally:
        bpy.data.scenes.remove(movie)
    written = sorted(Path(out).glob(stem.name + "*"), key=lambda p: p.stat().st_mtime)
    if not written:
        return None
    path = Path(out) / VIDEO_NAME
    os.replace(written[-1], path)
    for leftover in written[:-1]:
        leftover.unlink()
    return str(path)
