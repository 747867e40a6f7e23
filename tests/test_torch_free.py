"""Every Blender-side path in a Python where `import torch` fails (tests/scripts/torch_free_blender.py).

The child installs and registers the extension, draws every panel, bakes with a separate
trainer Python (this venv's, which has torch), exports in-process, and previews from a
run folder that holds only its generator.onnx, then from an analytic-base run (its prior in
numpy). Measured (2 shared cores, loaded): ~50-90 s, of which the analytic-base run ~15 s.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from blender_scenes import write_scene
from conftest import blender45_python

SCRIPT = Path(__file__).parent / "scripts" / "torch_free_blender.py"
PRIOR_INPUTS = ("opaque", "glass", "V", "P", "glass_mesh")  # the child saves the triangles where the prior used them


@pytest.fixture(scope="module", params=["5.0", "4.5"], ids=["blender5.0", "blender4.5"])
def outcome(request, tmp_path_factory):
    # 5.0: this venv (torch blocked in the child); 4.5: the second venv (bpy 4.5 and numpy only)
    python = sys.executable if request.param == "5.0" else blender45_python()
    work = tmp_path_factory.mktemp("torch_free")
    write_scene(work / "scene.blend", glass=("sphere",), orbit=True)
    env = dict(os.environ, BLENDER_USER_EXTENSIONS=str(work / "ext"), BLENDER_USER_CONFIG=str(work / "config"),
               OMP_NUM_THREADS="1")
    if request.param == "4.5":  # that venv has no checkout package: the parent builds the zip and trains
        from ssnrb.extension_zip import build_extension_zip

        env.update(SSNRB_TEST_ZIP=str(build_extension_zip(work / "dist", log=lambda line: None)),
                   SSNRB_TRAINER_PYTHON=sys.executable)
        env.pop("PYTHONPATH", None)
    proc = subprocess.run([python, str(SCRIPT), str(work)], capture_output=True, text=True, errors="replace",
                          env=env, timeout=1200)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT"):
            result = json.loads(line[len("RESULT"):])
            result["work"] = str(work)
            result["expected_blender"] = request.param
            print(json.dumps({k: v for k, v in result.items() if k != "error_log_text"}, indent=1))
            return result
    raise AssertionError(f"no result (exit {proc.returncode})\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")


def test_registers_and_draws_every_panel_without_torch(outcome):
    assert outcome["blender"].startswith(outcome["expected_blender"])
    assert outcome["torch_blocked"]
    assert outcome["preferences_drawn"] == ["trainer_python", "ssnrb.setup_trainer"]
    assert outcome["install"] == ["FINISHED"] and outcome["registered"]
    assert outcome["panels"] and outcome["panels_drawn"] == outcome["panels"]
    assert not outcome["torch_imported"]


def test_openexr_onnxruntime_and_tqdm_come_from_the_zips_own_wheels(outcome):
    """The linux zip's wheels, installed by Blender into the isolated user-extensions folder."""
    assert outcome["zip"].endswith("-linux_x64.zip")
    extensions = str(Path(outcome["work"]) / "ext" / ".local")
    assert set(outcome["bundled_from"]) == {"OpenEXR", "onnxruntime", "tqdm"}
    assert all(path.startswith(extensions) for path in outcome["bundled_from"].values()), outcome["bundled_from"]


def test_set_up_trainer_offline_is_one_clear_line(outcome):
    """Set up trainer with online access off, then with the package index unreachable: the reason, the log,
    the preference kept."""
    assert "online access is off" in outcome["setup_report_online_False"]
    report = outcome["setup_report_online_True"]
    assert "the package index could not be reached (offline?)" in report and "trainer-setup.log" in report
    assert "Traceback" not in report
    assert outcome["trainer_python_kept"]
    assert "/ext/.user/user_default/ssnrb/trainer/venv" in outcome["setup_venv"]


def test_set_up_trainer_shows_the_download_before_it_and_installs_it_hash_checked(outcome):
    """A real plan of the lock's tqdm file: the preferences show its size and a Download button (nothing
    installed yet); the operator's Download and install runs pip in --require-hashes mode. The new venv
    has tqdm only, so the check that the trainer modules import fails, and says so."""
    assert outcome["plan_state"] == "done"
    labels = [text for kind, text in outcome["plan_drawn"] if kind == "label"]
    headline = labels[1]  # the host is this disk's mirror here, files.pythonhosted.org on an artist's machine
    assert headline.startswith("Set up trainer will download 1 package, 80.2 kB, from "), headline
    assert headline.endswith("; each file checked against the sha256 in the add-on's trainer lock"), headline
    assert labels[2] == "tqdm 4.70.1: 80.2 kB"
    assert [text for kind, text in outcome["plan_drawn"] if kind.startswith("operator")] == [
        "ssnrb.setup_trainer", "ssnrb.setup_trainer.download=True", "ssnrb.dismiss_trainer_plan"]
    log = outcome["install_log"]
    assert "Would install tqdm-4.70.1" in log and "Successfully installed tqdm-4.70.1" in log
    assert "cannot import torch, safetensors, OpenEXR, onnx" in outcome["install_report"]
    assert outcome["trainer_python_kept_after_install"]


def test_bake_trains_in_the_trainer_python_and_leaves_the_onnx(outcome):
    assert outcome["planned_phases"] == ["export", "train", "onnx"]
    assert outcome["planned_trainer"] == [sys.executable, sys.executable]  # this venv: a separate Python with torch
    assert outcome["bake"] == ["FINISHED"]
    assert "generator.onnx" in outcome["run_files"] and "step_0000040.json" in outcome["run_files"]
    assert outcome["export"] == 0 and outcome["exported_frames"] == 2


# measured 0.943 of the bare lookup's error (the preview before glass shading: the broken variant, 1.0) and 0.79
# of EEVEE at its best's, under 5.0 and 4.5 alike (a dark world, clear glass, B after 40 steps)
BARE_LOOKUP_SHARE, EEVEE_SHARE = 0.97, 0.9


def test_preview_from_a_run_with_only_its_onnx(outcome):
    assert outcome["run_safetensors_left"] == []
    assert outcome["preview_operator"] == ["FINISHED"] and outcome["preview_image"]
    assert outcome["finite"] and outcome["mask_pixels"] > 0.5 * outcome["glass_pixels"] > 10
    assert outcome["render_settings_kept"], "the preview must leave the scene's render size and output path"
    # the scene probe's camera, the instrumented materials and world: the user's own data-blocks come back, no copies
    assert outcome["scene_data_changed"] == {}
    width, height = outcome["render_size"]
    assert width > height  # the test scene renders wider than high, so a square preview would fail here
    # the sidebar's Preview Size (28) is the larger side, not the dataset's 24, in the render's own aspect
    assert outcome["preview_shape"] == [round(28 * height / width), 28]
    assert outcome["changed_in_glass"] > 0.0
    assert outcome["outside_max"] == 0.0
    # absolute, against Cycles at 32 spp at the preview's own size: inside the glass and over the whole frame
    preview, eevee, lookup = (outcome[f"{name}_vs_cycles_in_glass"] for name in ("preview", "eevee", "lookup"))
    print(f"in the glass against Cycles: preview {preview:.4f}, EEVEE at its best {eevee:.4f}, bare lookup {lookup:.4f}")
    assert preview < BARE_LOOKUP_SHARE * lookup
    assert preview < EEVEE_SHARE * eevee
    assert outcome["preview_vs_cycles_whole"] <= outcome["eevee_vs_cycles_whole"]


def test_render_animation_writes_every_frame_resumes_and_reports_flicker(outcome):
    """Three frames of a camera move: the frames, Cycles beside them, a flicker report and the video; a second
    render of the same range finds every frame and renders none."""
    assert outcome["animation_rendered"] == [1, 2, 3]
    assert outcome["animation_pending_after"] == []
    assert [f"ssnrb_{i:04d}.png" for i in (1, 2, 3)] == [n for n in outcome["animation_files"] if n.endswith(".png")]
    assert "flicker.json" in outcome["animation_files"]
    flicker = outcome["animation_flicker"]
    assert flicker["pairs"] == 2 and flicker["cycles_change"] > 0  # the camera moved
    assert 0 <= flicker["ssnrb_vs_cycles"] < 1 and 0 <= flicker["eevee_vs_cycles"] < 1
    video = ["ssnrb.mp4"] if outcome["has_ffmpeg"] else []  # the bpy 4.5 module is built without FFmpeg
    assert (outcome["animation_video"] or "").endswith("ssnrb.mp4") == bool(video)
    assert outcome["animation_operator"] == ["FINISHED"]
    assert outcome["animation_operator_files"] == sorted(["ssnrb_0001.png", "ssnrb_0002.png", "ssnrb_0003.png"]
                                                         + video)


def test_preview_network_matches_torch_on_the_eevee_buffers(outcome, one_torch_thread):
    """The child's ONNX B on its EEVEE G-buffers (and its numpy prior) = torch B (weights set aside) to 1e-4."""
    from ssnrb.ml.models.checkpoint import load_generator
    from ssnrb.ml.models.inference import model_bounds

    work = Path(outcome["work"])
    run = work / "bake" / "run"
    for weights in (work / "weights_aside").glob("*.safetensors"):
        os.replace(weights, run / weights.name)
    arrays = np.load(work / "preview_arrays.npz")
    model = load_generator(run)
    with torch.no_grad():
        prior = (torch.from_numpy(arrays["prior"])[None],) if "prior" in arrays else ()  # the Bake's B: analytic base
        output = model(torch.from_numpy(arrays["opaque"])[None], torch.from_numpy(arrays["glass"])[None], *prior)
    expected = model_bounds(model).denormalise(output[0]).numpy()
    scale = float(np.abs(expected).max())
    assert np.abs(arrays["coordinates"] - expected).max() <= 1e-4 * max(1.0, scale)


def test_preview_of_an_analytic_base_run_computes_the_prior_in_numpy(outcome, one_torch_thread):
    """A B trained with --base analytic previews from its .onnx alone; its numpy prior (timed as its own
    stage) and its coordinates equal the torch pipeline's on the child's EEVEE buffers to 1e-4."""
    from ssnrb.ml.models.checkpoint import load_generator
    from ssnrb.ml.models.inference import model_bounds
    from ssnrb.ml.refraction.prior import prior_channels

    assert outcome["analytic_train"][:2] == [0, 0], outcome["analytic_train"][2]
    assert "prior" in outcome["analytic_timings"] and outcome["analytic_finite"]
    # the rays that leave the screen are followed through a Cycles probe of the scene (its Position pass read)
    assert outcome["analytic_probe"] == "SceneProbe" and "scene probe (Cycles)" in outcome["analytic_timings"]
    assert outcome["analytic_probe_seen"] > 0.3  # the test scene's floor and slab, around the sphere
    assert outcome["analytic_mask_pixels"] > 0.5 * outcome["analytic_glass_pixels"] > 10
    assert outcome["analytic_prior_valid"] > 0.5  # the sphere refracts the floor: the prior holds on most glass
    assert "glass_mesh" in np.load(Path(outcome["work"]) / "analytic_preview_arrays.npz")  # traced inside its triangles
    work = Path(outcome["work"])
    run = work / "analytic_run"
    for weights in (work / "analytic_weights_aside").glob("*.safetensors"):
        os.replace(weights, run / weights.name)
    arrays = dict(np.load(work / "analytic_preview_arrays.npz"))
    model = load_generator(run)
    bounds = model_bounds(model)
    batch = {name: torch.from_numpy(arrays[name])[None] for name in PRIOR_INPUTS if name in arrays}
    with torch.no_grad():
        prior = prior_channels(batch, bounds)
        output = model(batch["opaque"], batch["glass"], prior)
    assert np.abs(arrays["prior"] - prior[0].numpy()).max() <= 1e-4
    expected = bounds.denormalise(output[0]).numpy()
    assert np.abs(arrays["coordinates"] - expected).max() <= 1e-4 * max(1.0, float(np.abs(expected).max()))

    # at twice the training size (48 px for a 24-px export) B sees every 2nd pixel: torch's B there, its offset from
    # the full-resolution prior upsampled (ml/refraction/upsample.py) and added to it, against the ONNX preview
    from ssnrb.ml.refraction.upsample import glass_guide, guided_upsample

    assert outcome["analytic_larger_factor"] == 2
    arrays = dict(np.load(work / "analytic_larger_arrays.npz"))
    batch = {name: torch.from_numpy(arrays[name])[None] for name in PRIOR_INPUTS if name in arrays}
    with torch.no_grad():
        prior = prior_channels(batch, bounds)
        low_prior = prior[..., 1::2, 1::2]
        output = model(batch["opaque"][..., 1::2, 1::2], batch["glass"][..., 1::2, 1::2], low_prior)
        position = prior[:, :3] + guided_upsample(output[:, :3] - low_prior[:, :3], glass_guide(batch["glass"]), 2)
    glass = arrays["glass_mask"]
    expected = bounds.denormalise(position[0]).numpy()
    assert glass.sum() > 20
    assert np.abs(arrays["coordinates"] - expected)[:, glass].max() <= 1e-4 * max(1.0, float(np.abs(expected).max()))


def test_corrupt_onnx_and_unexpected_errors_reach_the_artist_as_one_line(outcome):
    report = outcome["corrupt_report"]
    assert "broken/run/generator.onnx: not a readable ONNX file" in report and "Traceback" not in report
    assert not outcome["rendered_after_corrupt"], "refused before any render"
    unexpected = outcome["unexpected_report"]
    assert "ZeroDivisionError: division by zero" in unexpected and outcome["error_log"] in unexpected
    assert "Traceback" not in unexpected
    assert "Traceback (most recent call last)" in outcome["error_log_text"]
    assert "1 / 0" in outcome["error_log_text"]


def test_format_layer_and_onnx_inference_import_with_neither_torch_nor_bpy(tmp_path):
    from conftest import run_python

    (tmp_path / "log.jsonl").write_text('{"split": "train", "step": 3, "loss": 0.5}\n{"split": "val", "step": 3}\n'
                                        '{"split": "train", "step": 4, "lo')  # a line cut by an interruption
    code = f"""
import sys
class Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'bpy', 'mathutils', 'bmesh'):
            raise ModuleNotFoundError(name + ' is blocked in this test', name=name)
sys.meta_path.insert(0, Blocked())
from ssnrb.formats import run_folder
from ssnrb.ssnrb_addon import bake_job, numpy_rbuffer, onnx_inference
record = run_folder.last_train_record({str(tmp_path)!r})
command = bake_job.train_command('python', 'data', {str(tmp_path)!r}, [])
print('OK', record['step'], '--resume' in command, 'torch' in sys.modules, 'bpy' in sys.modules)
"""
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["OK", "3", "False", "False", "False"]
