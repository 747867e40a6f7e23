"""Run in a fresh interpreter with BLENDER_USER_EXTENSIONS set: install the zip, bake, preview.

Prints one line 'RESULT {json}' with what tests/test_bake_preview.py asserts on.
"""

import hashlib
import json
import sys
from pathlib import Path

import bpy
import numpy as np

work = Path(sys.argv[1])
from ssnrb.extension_zip import build_extension_zip

zip_path = build_extension_zip(work / "dist")
assert bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default",
                                                enable_on_install=True) == {"FINISHED"}
addon = sys.modules["bl_ext.user_default.ssnrb"]
import importlib  # noqa: E402
import types  # noqa: E402

# The test scene is not in the zip (bench/ stays out): the checkout's bench/ joins the installed
# extension as its sub-package, so the scene builds against the installed add-on's own modules.
bench = types.ModuleType("bl_ext.user_default.ssnrb.bench")
bench.__path__ = [str(Path(__file__).resolve().parents[2] / "bench")]
sys.modules[bench.__name__] = bench
builder = importlib.import_module("bl_ext.user_default.ssnrb.bench.test_scene")
preview = importlib.import_module("bl_ext.user_default.ssnrb.ssnrb_addon.preview")

builder.build_test_scene(glass=("sphere",), texture="checker", orbit=True)
scene = bpy.context.scene
# Roles and ranges through the registered properties, as an artist would set them.
sphere = bpy.data.objects["GlassSphere"]
sphere.ssnrb.role = "REFRACTIVE"
sphere.ssnrb.movable = True
sphere.ssnrb.location_min, sphere.ssnrb.location_max = (-0.2, -0.1, 0.0), (0.2, 0.1, 0.1)
settings = scene.ssnrb
settings.output_dir = str(work / "bake")
settings.frames, settings.resolution, settings.spp = 40, 32, 2
settings.method, settings.model_size, settings.steps = "ssnrb", "xs", 300
blend = work / "scene.blend"
bpy.ops.wm.save_as_mainfile(filepath=str(blend))
before = hashlib.sha256(blend.read_bytes()).hexdigest()

bake = bpy.ops.ssnrb.bake()
after = hashlib.sha256(blend.read_bytes()).hexdigest()
run = work / "bake" / "run"
checkpoints = sorted(p.name for p in run.glob("step_*.safetensors"))

# The preview frame: the scene camera at its base pose (a view the sampler may never have drawn).
result = preview.run_preview(scene, str(run), to_images=True, cycles_spp=64, threads=1)
inside, outside = result.mask, ~result.glass_mask


def l1(a, b, where):
    return float(np.abs(np.asarray(a) - np.asarray(b))[where].mean())


# Batch use: `blender -b scene.blend -c ssnrb preview ...` reaches the same function.
cli_code = addon._cli(["preview", "--run", str(run), "--out", str(work / "cli_preview")])
cli_files = sorted(p.name for p in (work / "cli_preview").glob("preview.*"))

# The beyond-paper hybrid B through the same preview: its fallback pixels show the object textures.
import torch  # noqa: E402

from ssnrb.ml.export.onnx import export_onnx
from ssnrb.ml.train.train_generator import train

torch.set_num_threads(1)
train(work / "bake" / "dataset", method="hybrid", size="xs", steps=150, out_dir=work / "hybrid_run", device="cpu",
      lr=3e-3, progress=False)
export_onnx(work / "hybrid_run")  # the preview runs RUN/generator.onnx (the Bake writes it; train alone does not)
hybrid = preview.run_preview(scene, str(work / "hybrid_run"), to_images=False, threads=1)
hybrid_inside, hybrid_outside = hybrid.mask, ~hybrid.glass_mask

# The compositor as the artist's F12 sees it (EEVEE at 1 TAA sample, same resolution).
scene.render.engine = "BLENDER_EEVEE"
scene.eevee.taa_render_samples = 1
scene.render.resolution_x = scene.render.resolution_y = result.composite.shape[0]
scene.render.resolution_percentage = 100
scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
scene.render.image_settings.color_depth = "32"
scene.render.filepath = str(work / "f12.exr")
modes = {}
from ssnrb.formats.exr import read_exr

for mode in ("EEVEE", "SSNRB", "CYCLES"):
    scene.ssnrb.preview_mode = mode
    bpy.ops.render.render(write_still=True)
    channels = read_exr(work / "f12.exr")
    prefix = next(k for k in channels if k.endswith(".R") and "Composite" in k).rsplit(".", 1)[0]
    modes[mode] = np.stack([channels[f"{prefix}.{c}"] for c in "RGB"], axis=-1)

print("RESULT" + json.dumps({
    "cli_preview": cli_code, "cli_files": cli_files,
    "bake": sorted(bake), "blend_unchanged": before == after, "checkpoints": checkpoints,
    "dataset_frames": len(list((work / "bake" / "dataset" / "frames").glob("0*"))),
    "mask_pixels": int(inside.sum()), "glass_pixels": int(result.glass_mask.sum()),
    "eevee_vs_cycles_in_glass": l1(result.eevee, result.cycles, inside),
    "preview_vs_cycles_in_glass": l1(result.composite, result.cycles, inside),
    "preview_vs_eevee_in_glass": l1(result.composite, result.eevee, inside),
    "preview_vs_eevee_outside_max": float(np.abs(result.composite - result.eevee)[outside].max()),
    "milliseconds": result.milliseconds,
    "f12_ssnrb_vs_refraction_in_mask": l1(modes["SSNRB"], result.refraction, inside),
    "f12_ssnrb_vs_eevee_outside": l1(modes["SSNRB"], modes["EEVEE"], outside),
    "f12_eevee_vs_ssnrb_in_mask": l1(modes["EEVEE"], modes["SSNRB"], inside),
    "f12_cycles_vs_reference": l1(modes["CYCLES"], result.cycles, np.ones_like(inside)),
    "hybrid_mask_pixels": int(hybrid_inside.sum()), "hybrid_finite": bool(np.isfinite(hybrid.composite).all()),
    "hybrid_vs_eevee_in_glass": l1(hybrid.composite, hybrid.eevee, hybrid_inside),
    "hybrid_vs_eevee_outside_max": float(np.abs(hybrid.composite - hybrid.eevee)[hybrid_outside].max()),
}))
