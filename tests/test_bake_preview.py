"""Through the installed extension: roles set by properties, Bake, then the EEVEE preview."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parent / "scripts" / "installed_bake_preview.py"


@pytest.fixture(scope="module")
def outcome(tmp_path_factory):
    work = tmp_path_factory.mktemp("installed")
    env = dict(os.environ, BLENDER_USER_EXTENSIONS=str(work / "ext"), BLENDER_USER_CONFIG=str(work / "config"))
    proc = subprocess.run([sys.executable, str(SCRIPT), str(work)], capture_output=True, text=True, env=env,
                          timeout=1200)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT"):
            result = json.loads(line[len("RESULT"):])
            print(json.dumps(result, indent=1))
            return result
    raise AssertionError(f"no result (exit {proc.returncode})\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")


def test_bake_writes_dataset_and_checkpoint_and_leaves_the_blend(outcome):
    assert outcome["bake"] == ["FINISHED"]
    assert outcome["blend_unchanged"]
    assert outcome["dataset_frames"] == 40
    assert outcome["checkpoints"], "the bake must leave a checkpoint"


def test_preview_is_closer_to_cycles_inside_the_glass_and_equal_outside(outcome):
    assert outcome["mask_pixels"] > 0.5 * outcome["glass_pixels"] > 20
    assert outcome["preview_vs_eevee_in_glass"] > 0.02, "the preview must change the glass pixels"
    assert outcome["preview_vs_cycles_in_glass"] < 0.8 * outcome["eevee_vs_cycles_in_glass"]
    assert outcome["preview_vs_eevee_outside_max"] == 0.0


def test_compositor_switch_shows_each_source(outcome):
    assert outcome["f12_ssnrb_vs_refraction_in_mask"] < 0.02
    assert outcome["f12_ssnrb_vs_eevee_outside"] < 1e-4
    assert outcome["f12_eevee_vs_ssnrb_in_mask"] > 0.02
    assert outcome["f12_cycles_vs_reference"] < 1e-4


def test_preview_through_the_cli_handler(outcome):
    assert outcome["cli_preview"] == 0
    assert outcome["cli_files"] == ["preview.exr", "preview.png"]


def test_hybrid_preview_composites_inside_the_glass_only(outcome):
    assert outcome["hybrid_finite"]
    assert outcome["hybrid_mask_pixels"] > 0.5 * outcome["glass_pixels"]
    assert outcome["hybrid_vs_eevee_in_glass"] > 0.02
    assert outcome["hybrid_vs_eevee_outside_max"] == 0.0
