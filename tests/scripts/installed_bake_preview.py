"""Run in a fresh interpreter with BLENDER_USER_EXTENSIONS set: install the zip, bake, preview.

Prints one line 'RESULT {json}' with what tests/test_bake_preview.py asserts on.
"""

import hashlib
import json
import sys
import time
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

# The preview keeps EEVEE's glass-free lit image to itself; keep a copy of each render's images
# (the real ones, passed through unchanged) for the identity and oracle composites below.
render_module = importlib.import_module("bl_ext.user_default.ssnrb.ssnrb_addon.render")
preview_images = {}
render_preview = render_module.FrameRenderer.render_preview


def render_preview_keeping_images(self, *args, **kwargs):
    gbuffer, images = render_preview(self, *args, **kwargs)
    preview_images.update(images)
    return gbuffer, images


render_module.FrameRenderer.render_preview = render_preview_keeping_images
# Likewise B's R-buffer, for which glass pixels the hybrid falls back to the object textures.
inference_module = importlib.import_module("bl_ext.user_default.ssnrb.ssnrb_addon.onnx_inference")
predicted_rbuffers = []
predict_rbuffer = inference_module.predict_rbuffer


def predict_rbuffer_keeping_result(*args, **kwargs):
    predicted_rbuffers.append(predict_rbuffer(*args, **kwargs))
    return predicted_rbuffers[-1]


inference_module.predict_rbuffer = predict_rbuffer_keeping_result

# The preview frame: the scene camera at its base pose (a view the sampler may never have drawn), at the
# scene's render size (its larger side, as the preview's default is).
scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 32, 24, 100
result = preview.run_preview(scene, str(run), to_images=True, cycles_spp=64, threads=1)
preview_seconds = []  # the same preview twice more (its images kept): the network and EEVEE's shaders are warm
for _ in range(2):
    started = time.perf_counter()
    preview.run_preview(scene, str(run), to_images=False, threads=1)
    preview_seconds.append(time.perf_counter() - started)
lit = preview_images["lit"].copy()
inside, outside = result.mask, ~result.glass_mask
glass = result.glass_mask

# The independent reference: the numpy tracer through the scene's meshes, one ray per pixel centre.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/
from blender_meshes import world_mesh  # noqa: E402
from reference_tracer import trace_refraction  # noqa: E402

from ssnrb.formats.camera import camera_ray_directions, ndc_to_pixel, project_points

view, projection = np.array(result.camera["view"]), np.array(result.camera["projection"])
size = lit.shape[0]
origin, directions = camera_ray_directions(view, projection, size, size)
sphere = bpy.data.objects["GlassSphere"]
glass_mesh, smooth, normals = world_mesh(sphere)
ior = next(n for n in sphere.active_material.node_tree.nodes if n.type == "BSDF_GLASS").inputs["IOR"].default_value
traced = trace_refraction(origin, directions, [(glass_mesh, float(ior), smooth, normals)],
                          [world_mesh(bpy.data.objects[name])[0] for name in ("Floor", "Wall")])
traced_valid = traced["valid"] & glass


def bilinear(image, row, column):
    """image (H,W,3) at continuous (row, column), pixel centres at +0.5, clamped to the border."""
    height, width = image.shape[:2]
    y = np.clip(row - 0.5, 0, height - 1)
    x = np.clip(column - 0.5, 0, width - 1)
    y0, x0 = np.minimum(np.floor(y).astype(int), height - 2), np.minimum(np.floor(x).astype(int), width - 2)
    fy, fx = (y - y0)[..., None], (x - x0)[..., None]
    return ((1 - fy) * (1 - fx) * image[y0, x0] + (1 - fy) * fx * image[y0, x0 + 1]
            + fy * (1 - fx) * image[y0 + 1, x0] + fy * fx * image[y0 + 1, x0 + 1])


# Identity: the lit glass-free image at the glass pixel itself (refraction ignored). Oracle: that
# image at the traced target's projection; where the traced path is invalid, EEVEE's own glass
# (as the preview shows where its B has no usable prediction).
identity_composite = np.where(glass[..., None], lit, result.eevee)
row, column = ndc_to_pixel(project_points(view, projection, np.nan_to_num(traced["position"]))[0], size, size)
oracle_composite = np.where(traced_valid[..., None], bilinear(lit, row, column), result.eevee)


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
      lr=3e-3, base="opaque", progress=False)  # the plain base its preview bounds were measured with
export_onnx(work / "hybrid_run")  # the preview runs RUN/generator.onnx (the Bake writes it; train alone does not)
hybrid = preview.run_preview(scene, str(work / "hybrid_run"), to_images=False, threads=1)
hybrid_inside, hybrid_outside = hybrid.mask, ~hybrid.glass_mask
assert np.array_equal(hybrid.glass_mask, glass) and np.allclose(preview_images["lit"], lit, atol=1e-6)
hybrid_fallback = np.asarray(predicted_rbuffers[-1]["fallback"]).reshape(glass.shape) & glass
screen_lookup = glass & ~hybrid_fallback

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

# Scores against Cycles on the scene's glass mask ("in_glass") and, for the hybrid, on the glass
# pixels where it uses the screen lookup ("screen_lookup"); "_in_mask" is the network's own mask.
print("RESULT" + json.dumps({
    "cli_preview": cli_code, "cli_files": cli_files,
    "bake": sorted(bake), "blend_unchanged": before == after, "checkpoints": checkpoints,
    "dataset_frames": len(list((work / "bake" / "dataset" / "frames").glob("0*"))),
    "mask_pixels": int(inside.sum()), "glass_pixels": int(glass.sum()), "traced_valid_pixels": int(traced_valid.sum()),
    "preview_shape": list(result.composite.shape), "warm_preview_seconds": preview_seconds,
    "eevee_without_refraction_vs_cycles_in_glass": l1(modes["EEVEE"], result.cycles, glass),
    "eevee_vs_cycles_in_glass": l1(result.eevee, result.cycles, glass),
    "identity_vs_cycles_in_glass": l1(identity_composite, result.cycles, glass),
    "oracle_vs_cycles_in_glass": l1(oracle_composite, result.cycles, glass),
    "preview_vs_cycles_in_glass": l1(result.composite, result.cycles, glass),
    "preview_valid_of_traced_valid": float((inside & traced_valid).sum() / traced_valid.sum()),
    "preview_vs_eevee_in_mask": l1(result.composite, result.eevee, inside),
    "preview_vs_eevee_outside_max": float(np.abs(result.composite - result.eevee)[outside].max()),
    "milliseconds": result.milliseconds,
    "f12_ssnrb_vs_refraction_in_mask": l1(modes["SSNRB"], result.refraction, inside),
    "f12_ssnrb_vs_eevee_outside": l1(modes["SSNRB"], modes["EEVEE"], outside),
    "f12_eevee_vs_ssnrb_in_mask": l1(modes["EEVEE"], modes["SSNRB"], inside),
    "f12_cycles_vs_reference": l1(modes["CYCLES"], result.cycles, np.ones_like(inside)),
    "hybrid_finite": bool(np.isfinite(hybrid.composite).all()), "hybrid_mask_pixels": int(hybrid_inside.sum()),
    "hybrid_fallback_pixels": int(hybrid_fallback.sum()),
    "hybrid_vs_cycles_in_glass": l1(hybrid.composite, result.cycles, glass),
    "hybrid_valid_of_traced_valid": float((hybrid_inside & traced_valid).sum() / traced_valid.sum()),
    "hybrid_vs_cycles_screen_lookup": l1(hybrid.composite, result.cycles, screen_lookup),
    "identity_vs_cycles_screen_lookup": l1(identity_composite, result.cycles, screen_lookup),
    "oracle_vs_cycles_screen_lookup": l1(oracle_composite, result.cycles, screen_lookup),
    "hybrid_vs_eevee_in_mask": l1(hybrid.composite, hybrid.eevee, hybrid_inside),
    "hybrid_vs_eevee_outside_max": float(np.abs(hybrid.composite - hybrid.eevee)[hybrid_outside].max()),
}))
