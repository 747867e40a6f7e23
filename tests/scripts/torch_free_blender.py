"""The Blender side in a Python whose `import torch` fails, as in a stock Blender.

Run in a fresh interpreter with BLENDER_USER_EXTENSIONS set: argv[1] = work folder holding
scene.blend (the test scene, written by the parent). Installs the extension zip, draws
every panel, bakes (export child, then training and the ONNX export in a trainer Python
that has torch: this venv's), exports a tiny dataset in this process, hides the run's
weights so only generator.onnx is left, previews from it, does the same with a B trained on
the analytic base (its prior computed in numpy), and checks that a corrupt
.onnx and an unexpected exception reach the artist as one clear line. Prints
'RESULT {json}' for tests/test_torch_free.py.
"""

import importlib
import json
import shutil
import sys
from pathlib import Path


class TorchBlocked:
    """`import torch` (and its submodules) fails here, as in Blender's own Python."""

    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError("No module named 'torch' (blocked: the Blender side must not need it)",
                                      name="torch")


class BundledOnlyFromTheExtension:
    """OpenEXR, onnxruntime and their pure-Python dependencies import only from the wheels the
    installed zip brought (BLENDER_USER_EXTENSIONS/.local/...), never from this venv."""

    NAMES = ("OpenEXR", "onnxruntime", "flatbuffers", "google", "tqdm")

    def find_spec(self, name, path=None, target=None):
        if path is not None or name not in self.NAMES:
            return None  # a submodule resolves under its package's own (extension) folder
        import importlib.machinery
        import os

        folders = [p for p in sys.path if p.startswith(os.environ["BLENDER_USER_EXTENSIONS"])]
        spec = importlib.machinery.PathFinder.find_spec(name, folders)
        if spec is None:
            raise ModuleNotFoundError(f"No module named {name!r} among the extension's wheels", name=name)
        return spec


sys.meta_path.insert(0, TorchBlocked())
sys.meta_path.insert(0, BundledOnlyFromTheExtension())
try:
    import torch  # noqa: F401
    torch_blocked = False
except ModuleNotFoundError:
    torch_blocked = True

import bpy  # noqa: E402
import numpy as np  # noqa: E402

work = Path(sys.argv[1])
tests = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(tests))
import os  # noqa: E402

# The parent may hand over the zip and the trainer (under bpy 4.5 this Python has neither torch nor
# the checkout's package); otherwise this venv builds the zip and is the trainer.
if os.environ.get("SSNRB_TEST_ZIP"):
    zip_path = Path(os.environ["SSNRB_TEST_ZIP"])
else:
    from ssnrb.extension_zip import build_extension_zip

    zip_path = build_extension_zip(work / "dist")
trainer = os.environ.get("SSNRB_TRAINER_PYTHON", sys.executable)
bpy.ops.wm.open_mainfile(filepath=str(work / "scene.blend"), load_ui=False)
install = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default",
                                                   enable_on_install=True)
NAME = "bl_ext.user_default.ssnrb"
addon = sys.modules[NAME]
registered = all(cls.is_registered for cls in addon.classes())
result = {"install": sorted(install), "registered": registered, "torch_blocked": torch_blocked}
import OpenEXR  # noqa: E402
import onnxruntime  # noqa: E402
import tqdm  # noqa: E402

result["zip"] = zip_path.name
result["bundled_from"] = {module.__name__: module.__file__ for module in (OpenEXR, onnxruntime, tqdm)}

# every panel of the installed extension draws (the recording layout of tests/test_panels.py)
from panel_recording import Context, RecordingLayout  # noqa: E402

scene = bpy.context.scene
drawn_panels = set()
for obj in (scene.objects["GlassSphere"], scene.objects["Floor"]):
    for panel in [cls for cls in addon.panels.CLASSES if issubclass(cls, bpy.types.Panel)]:
        drawn = []
        context = Context(obj)
        if hasattr(panel, "poll") and not panel.poll(context):
            continue
        panel.draw(type("PanelSelf", (), {"layout": RecordingLayout(drawn)})(), context)
        if drawn:
            drawn_panels.add(panel.__name__)
result["panels_drawn"] = sorted(drawn_panels)
result["panels"] = sorted(cls.__name__ for cls in addon.panels.CLASSES if issubclass(cls, bpy.types.Panel))
preferences_drawn = []
preferences = bpy.context.preferences.addons[NAME].preferences
addon.panels.preferences.SSNRB_AddonPreferences.draw(
    type("PreferencesSelf", (), {"layout": RecordingLayout(preferences_drawn), "bl_rna": preferences.bl_rna})(),
    bpy.context)
result["preferences_drawn"] = [name for kind, name in preferences_drawn if kind in ("prop", "operator")]
result["blender"] = bpy.app.version_string

# Bake: the trainer Python is a separate interpreter that has torch
bpy.context.preferences.addons[NAME].preferences.trainer_python = trainer
settings = scene.ssnrb
settings.output_dir = str(work / "bake")
settings.frames, settings.resolution, settings.spp = 8, 24, 1
settings.method, settings.model_size, settings.steps, settings.device = "ssnrb", "xs", 40, "cpu"
bake_module = importlib.import_module(NAME + ".ssnrb_addon.bake")
planned = bake_module.plan_scene_bake(scene)
result["planned_phases"] = [step.phase for step in planned.steps]
result["planned_trainer"] = [step.command[0] for step in planned.steps if step.phase in ("train", "onnx")]
result["bake"] = sorted(bpy.ops.ssnrb.bake())
run = work / "bake" / "run"
result["run_files"] = sorted(p.name for p in run.iterdir() if p.is_file())

# export in this process (no torch here)
result["export"] = addon._cli(["export", "--out", str(work / "tiny_export"), "--frames", "2", "--res", "16",
                               "--spp", "1", "--no-beauty"])
manifest = json.loads((work / "tiny_export" / "dataset.json").read_text())
result["exported_frames"] = sum(f["status"] == "done" for f in manifest["frames"].values())

# only the .onnx is left of the trained network (the weights go aside for the parent's torch check)
aside = work / "weights_aside"
aside.mkdir()
for weights in run.glob("*.safetensors"):
    shutil.move(str(weights), aside / weights.name)
result["run_safetensors_left"] = sorted(p.name for p in run.glob("*.safetensors"))
preview_module = importlib.import_module(NAME + ".ssnrb_addon.preview")
settings.preview_resolution = 28  # the sidebar's Preview Size (the dataset is 24 px)
render_before = [scene.render.resolution_x, scene.render.resolution_y, scene.render.filepath]
preview = preview_module.run_preview(scene, str(run), to_images=True, threads=1, cycles_spp=32, compare=True)
bare = preview_module.run_preview(scene, str(run), to_images=False, threads=1, shading="lookup", compare=True)  # as it was
result["render_settings_kept"] = render_before == [scene.render.resolution_x, scene.render.resolution_y,
                                                   scene.render.filepath]
inside, outside = preview.mask, ~preview.glass_mask
np.savez(work / "preview_arrays.npz", opaque=preview.inputs["opaque"], glass=preview.inputs["glass"],
         coordinates=preview.prediction["coordinates"],
         **({"prior": preview.prediction["prior"]} if "prior" in preview.prediction else {}))
result.update(
    mask_pixels=int(inside.sum()), glass_pixels=int(preview.glass_mask.sum()), preview_shape=list(preview.mask.shape),
    render_size=[scene.render.resolution_x, scene.render.resolution_y],
    finite=bool(np.isfinite(preview.composite).all()),
    changed_in_glass=float(np.abs(preview.composite - preview.eevee)[inside].mean()) if inside.any() else 0.0,
    **{f"{name}_vs_cycles_in_glass": float(np.abs(image - preview.cycles)[preview.glass_mask].mean())
       for name, image in (("preview", preview.composite), ("eevee", preview.eevee), ("lookup", bare.composite))},
    **{f"{name}_vs_cycles_whole": float(np.abs(image - preview.cycles).mean())
       for name, image in (("preview", preview.composite), ("eevee", preview.eevee))},
    outside_max=float(np.abs(preview.composite - preview.eevee)[outside].max()),
    preview_image="SSNRB Preview" in bpy.data.images,
    preview_operator=sorted(bpy.ops.ssnrb.preview()),
)

# Render Animation with SSNRB: three frames of a camera move, with Cycles beside for the flicker report; a
# second call finds every frame there and renders none (resume)
camera = scene.camera
for frame, shift in ((1, 0.0), (3, 0.3)):
    camera.location.x += shift
    camera.keyframe_insert("location", frame=frame)
scene.frame_start, scene.frame_end = 1, 3
animation_module = importlib.import_module(NAME + ".ssnrb_addon.render_animation")
first = animation_module.AnimationRender(scene, str(run), work / "animation", (1, 3), cycles_spp=4, compare=True)
while first.render_next() is not None:
    pass
first_report = first.finish()
again = animation_module.AnimationRender(scene, str(run), work / "animation", (1, 3), cycles_spp=4, compare=True)
result.update(has_ffmpeg=bpy.app.build_options.codec_ffmpeg, animation_rendered=first_report["rendered"], animation_pending_after=again.pending,
              animation_files=sorted(p.name for p in (work / "animation").iterdir() if p.is_file()),
              animation_flicker=first_report["flicker"], animation_video=first_report.get("video"))
settings.render_output = str(work / "operator_animation")
result["animation_operator"] = sorted(bpy.ops.ssnrb.render_animation())
result["animation_operator_files"] = sorted(p.name for p in (work / "operator_animation").glob("ssnrb*"))

# a B on the analytic base, trained and exported in the trainer Python on the Bake's dataset: its
# preview computes the prior in numpy (image_space/analytic_prior.py), again from the .onnx alone
import subprocess  # noqa: E402
import time  # noqa: E402

analytic_run = work / "analytic_run"
started = time.perf_counter()
trained = subprocess.run([trainer, "-m", "ssnrb", "train", str(work / "bake" / "dataset"), "--out",
                          str(analytic_run), "--method", "ssnrb", "--size", "xs", "--steps", "4", "--device", "cpu",
                          "--base", "analytic"], capture_output=True, text=True)
exported = subprocess.run(bake_module.bake_job.onnx_command(trainer, str(analytic_run)), capture_output=True,
                          text=True) if trained.returncode == 0 else trained
result["analytic_train"] = [trained.returncode, exported.returncode, (trained.stderr + exported.stderr)[-2000:]]
(work / "analytic_weights_aside").mkdir()
for weights in analytic_run.glob("*.safetensors"):
    shutil.move(str(weights), work / "analytic_weights_aside" / weights.name)


def scene_data():
    """What the user's file holds that a preview must leave as it was: data-blocks by kind, the scene's camera and
    world, each object's materials."""
    kinds = {kind: sorted(block.name for block in getattr(bpy.data, kind))
             for kind in ("objects", "cameras", "worlds", "materials", "meshes", "lights")}
    return {**kinds, "camera": scene.camera.name, "world": scene.world.name if scene.world else None,
            "slots": {obj.name: [slot.material.name if slot.material else None for slot in obj.material_slots]
                      for obj in scene.objects}}


data_before = scene_data()
analytic = preview_module.run_preview(scene, str(analytic_run), to_images=False, threads=1)
result["analytic_seconds"] = time.perf_counter() - started
# B's inputs, and the glass objects' triangles where the prior traced inside them
PRIOR_INPUTS = ("opaque", "glass", "V", "P", "glass_mesh")
np.savez(work / "analytic_preview_arrays.npz", **{name: analytic.inputs[name] for name in PRIOR_INPUTS
                                                  if analytic.inputs.get(name) is not None},
         prior=analytic.prediction["prior"], coordinates=analytic.prediction["coordinates"])
# the same run previewed at twice its training size: B on every 2nd pixel, its offset upsampled (image_space/upsample.py)
larger = preview_module.run_preview(scene, str(analytic_run), to_images=False, threads=1, resolution=48)
np.savez(work / "analytic_larger_arrays.npz", **{name: larger.inputs[name] for name in PRIOR_INPUTS
                                                 if larger.inputs.get(name) is not None},
         glass_mask=larger.glass_mask, prior=larger.prediction["prior"], coordinates=larger.prediction["coordinates"])
result["analytic_larger_factor"] = larger.prediction["factor"]
data_after = scene_data()
result["scene_data_changed"] = {key: [data_before[key], data_after[key]] for key in data_before
                                if data_before[key] != data_after[key]}
result.update(analytic_timings=sorted(analytic.milliseconds), analytic_mask_pixels=int(analytic.mask.sum()),
              analytic_glass_pixels=int(analytic.glass_mask.sum()),
              analytic_prior_valid=float(analytic.prediction["prior"][5][analytic.glass_mask].mean()),
              analytic_finite=bool(np.isfinite(analytic.composite).all()),
              analytic_probe=type(analytic.world).__name__,
              analytic_probe_seen=float(np.isfinite(getattr(analytic.world, "distance", np.array([np.inf]))).mean()))

# a corrupt .onnx: one clear line naming the file, before anything is rendered
bpy.data.images.remove(bpy.data.images["SSNRB Preview"])
broken = work / "broken"
(broken / "run").mkdir(parents=True)
(broken / "run" / "generator.onnx").write_bytes(np.random.default_rng(0).bytes(2048))
settings.output_dir = str(broken)
try:
    bpy.ops.ssnrb.preview()
    result["corrupt_report"] = ""
except RuntimeError as error:  # bpy.ops raises an operator's ERROR report
    result["corrupt_report"] = str(error)
result["rendered_after_corrupt"] = "SSNRB Preview" in bpy.data.images

# Set up trainer with the package index out of reach: one clear line, the preference untouched
pip_environment = {key: value for key, value in os.environ.items() if key.startswith("PIP_")}
for key, value in {"PIP_CONFIG_FILE": os.devnull, "PIP_INDEX_URL": "http://127.0.0.1:9/simple", "PIP_FIND_LINKS": "",
                   "PIP_EXTRA_INDEX_URL": "", "PIP_RETRIES": "0", "PIP_TIMEOUT": "1", "PIP_NO_CACHE_DIR": "1"}.items():
    os.environ[key] = value
preferences = bpy.context.preferences.addons[NAME].preferences
before = preferences.trainer_python
for allowed in (False, True):  # Blender's Allow Online Access off (the bpy module's default), then on
    bpy.context.preferences.system.use_online_access = allowed
    try:
        bpy.ops.ssnrb.setup_trainer()
        result[f"setup_report_online_{allowed}"] = ""
    except RuntimeError as error:
        result[f"setup_report_online_{allowed}"] = str(error)
result["setup_venv"] = str(importlib.import_module(NAME + ".ssnrb_addon.bake").trainer_venv())
result["trainer_python_kept"] = preferences.trainer_python == before

# With the index back: a real plan (the lock's tqdm file only, to keep it small) shown in the preferences
# before anything is downloaded, then Download and install through the operator, hash-checked
for key in [key for key in os.environ if key.startswith("PIP_")]:
    del os.environ[key]
os.environ.update(pip_environment)
setup = importlib.import_module(NAME + ".ssnrb_addon.trainer_setup")
bake_module = importlib.import_module(NAME + ".ssnrb_addon.bake")
shutil.rmtree(bake_module.trainer_venv(), ignore_errors=True)
small = tuple(entry for entry in setup.locked_files() if entry.name == "tqdm")
planning = setup.plan_trainer_download(bake_module.trainer_venv(), files=small)
planning.start()
result["plan_state"] = planning.wait(poll_seconds=0.2).state
setup.PLANS["setup"] = planning.plan
plan_drawn = []
addon.panels.preferences.SSNRB_AddonPreferences.draw(
    type("PreferencesSelf", (), {"layout": RecordingLayout(plan_drawn), "bl_rna": preferences.bl_rna})(),
    bpy.context)
result["plan_drawn"] = plan_drawn
try:
    bpy.ops.ssnrb.setup_trainer(download=True)
    result["install_report"] = ""
except RuntimeError as error:
    result["install_report"] = str(error)
result["install_log"] = (bake_module.trainer_venv().parent / setup.LOG_NAME).read_text()
result["trainer_python_kept_after_install"] = preferences.trainer_python == before

# an unexpected exception in an operator: its type and message, and the log with the traceback
reporting = importlib.import_module(NAME + ".operators.reporting")


class SSNRB_OT_fails_unexpectedly(bpy.types.Operator):
    bl_idname = "ssnrb.fails_unexpectedly"
    bl_label = "Fails Unexpectedly"

    @reporting.reports_errors
    def execute(self, context):
        return {"FINISHED"} if 1 / 0 else {"CANCELLED"}


bpy.utils.register_class(SSNRB_OT_fails_unexpectedly)
try:
    bpy.ops.ssnrb.fails_unexpectedly()
    result["unexpected_report"] = ""
except RuntimeError as error:
    result["unexpected_report"] = str(error)
error_log = broken / "logs" / reporting.ERROR_LOG_NAME
result["error_log"] = str(error_log)
result["error_log_text"] = error_log.read_text() if error_log.is_file() else ""
result["torch_imported"] = "torch" in sys.modules
print("RESULT" + json.dumps(result))
# bpy 4.5 deadlocks in a C++ static destructor at exit once it has rendered (see ssnrb/__main__.py)
sys.stdout.flush()
os._exit(0)
