"""Blender's render chatter goes to the dataset's export.log, not between the progress bars."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from blender_scenes import write_scene
from conftest import REPO, run_python

RENDER_CALLS_PER_FRAME = 3  # data layers, glass layers (one glass object: rendered), screen texture


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("scene") / "scene.blend", glass=("sphere",), sphere_segments=16)


def _chatter(text: str) -> list[str]:
    return [line for line in text.splitlines() if "Saved:" in line or "Fra:" in line]


def test_export_console_shows_progress_and_keeps_blender_output_in_the_log(blend, tmp_path):
    data = tmp_path / "data"
    result = subprocess.run([sys.executable, "-m", "ssnrb", "export", str(blend), "--out", str(data), "--frames",
                             "2", "--res", "16", "--no-beauty"], capture_output=True, text=True, timeout=300,
                            cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert _chatter(result.stdout + result.stderr) == []
    assert "2/2" in result.stderr  # tqdm still reaches the terminal
    log = data / "export.log"
    assert f"Blender's output: {log}" in result.stdout
    saved = [line for line in log.read_text().splitlines() if "Saved:" in line]
    assert len(saved) == 2 * RENDER_CALLS_PER_FRAME


def test_a_failed_render_names_the_log_and_gives_the_terminal_back(blend, tmp_path):
    data = tmp_path / "data"
    code = f"""
import os, sys
from ssnrb.errors import SsnrbError
from ssnrb.ssnrb_addon.dataset_export import ExportSettings, export_scene
from ssnrb.ssnrb_addon.scene_file import open_scene

scene, scene_file = open_scene({str(blend)!r}, inside_blender=False)

def remove_camera(done, total, timings):
    scene.camera = None  # the second frame cannot render

try:
    export_scene(scene, ExportSettings(out={str(data)!r}, frames=3, resolution=16, beauty=False),
                 progress=remove_camera)
except SsnrbError as error:
    os.write(1, b"descriptor 1 is the terminal again\\n")
    print(f"error: {{error}}", file=sys.stderr)
    sys.exit(3)
"""
    result = run_python(code)
    log = data / "export.log"
    assert result.returncode == 3, result.stderr
    assert f"no camera (Blender's output: {log})" in result.stderr
    assert "descriptor 1 is the terminal again" in result.stdout
    assert _chatter(result.stdout + result.stderr) == []
    lines = log.read_text().splitlines()
    assert len([line for line in lines if "Saved:" in line]) == RENDER_CALLS_PER_FRAME  # the first frame
    assert "Error: Cannot render, no camera" in lines
    assert not any("descriptor 1" in line for line in lines)


def test_a_preview_log_is_removed_after_success_and_named_after_a_failure():
    import bpy

    from ssnrb.errors import SsnrbError
    from ssnrb.ssnrb_addon.console_log import blender_output_kept_on_failure

    bpy.ops.wm.read_homefile(use_empty=True)
    with blender_output_kept_on_failure("preview") as log:
        print("Blender talking")  # sys.stdout follows descriptor 1 into the log
    assert not os.path.exists(log)
    with pytest.raises(SsnrbError) as caught:
        with blender_output_kept_on_failure("preview") as log:
            bpy.ops.render.render()  # an empty scene has no camera
    assert str(caught.value) == f"preview failed: Error: Cannot render, no camera (Blender's output: {log})"
    assert "Error: Cannot render, no camera" in Path(log).read_text().splitlines()
    os.unlink(log)
