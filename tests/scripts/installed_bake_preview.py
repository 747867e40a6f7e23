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

# The test scene ships in the zip, so it builds against the installed add-on's own modules.
builder = importlib.import_module("bl_ext.user_default.ssnrb.ssnrb_addon.scenes.slab_and_sphere")
preview = importlib.import_module("bl_ext.user_default.ssnrb.ssnrb_addon.preview")

# A textured sky that shows above a low back wall and in the glass, a sphere tinted by Volume Absorption and
# a clear slab turned so the camera sees its face at a grazing angle: the faults an artist sees first (a black
# world, lost tint, no Fresnel) change these pixels.
builder.build_test_scene(glass=("sphere", "slab"), texture="checker", orbit=True, world="gradient", tinted=True,
                         wall=1.6, slab_turn=1.2)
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
bake_report = bpy.context.window_manager.ssnrb_job.bake_report
bake_error = bpy.data.images.get("SSNRB Bake Error")
bake_error_size = list(bake_error.size) if bake_error is not None else None
shipped = json.loads((run / "shipped.json").read_text())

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
# scene's render size and aspect (the preview's default).
scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 32, 24, 100
result = preview.run_preview(scene, str(run), to_images=True, cycles_spp=64, threads=1, compare=True)
preview_seconds = []  # the same preview twice more (its images kept): the network and EEVEE's shaders are warm
for _ in range(2):
    started = time.perf_counter()
    preview.run_preview(scene, str(run), to_images=False, threads=1, compare=True)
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
height, width = lit.shape[:2]
origin, directions = camera_ray_directions(view, projection, height, width)
glass_meshes = []
for name in ("GlassSphere", "GlassSlab"):
    glass_object = bpy.data.objects[name]
    glass_mesh, smooth, normals = world_mesh(glass_object)
    ior = next(n for n in glass_object.active_material.node_tree.nodes
               if n.type == "BSDF_GLASS").inputs["IOR"].default_value
    glass_meshes.append((glass_mesh, float(ior), smooth, normals))
traced = trace_refraction(origin, directions, glass_meshes,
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
row, column = ndc_to_pixel(project_points(view, projection, np.nan_to_num(traced["position"]))[0], height, width)
oracle_composite = np.where(traced_valid[..., None], bilinear(lit, row, column), result.eevee)
# The same three with the preview's glass shading (Fresnel, reflection, absorption): identity refracts nothing
# (the point straight behind), oracle refracts to the traced target; and the preview with Fresnel dropped,
# the broken variant the absolute bound must catch.
from ssnrb.formats.frames import SceneBounds  # noqa: E402

box = json.loads((work / "bake" / "dataset" / "dataset.json").read_text())["bounds"]  # the run's box
bounds = SceneBounds(tuple(box["min"]), tuple(box["max"]))
scene_roles = addon.ssnrb_addon.roles.gather_roles(scene)
optics = preview.glass_optics(scene_roles)
slot_of = {g.name: g.slot for g in scene_roles.glass}
from ssnrb.formats import glass_peels  # noqa: E402

per_object = glass_peels.unpack(result.gbuffer, list(slot_of.values()))  # the preview's glass comes as depth peels
tinted_sphere = per_object[f"glass{slot_of['GlassSphere']}.coverage"] > 0.5
grazing_slab = (per_object[f"glass{slot_of['GlassSlab']}.coverage"] > 0.5) & ~tinted_sphere
straight = np.stack([result.gbuffer[f"opaque.position.{a}"] for a in "xyz"])
lights = preview.scene_emitters(scene)  # the composites below shade as the preview does, the scene's lights included
shade = lambda points, **kw: preview.shade_glass(result.gbuffer, result.inputs, result.camera, points, lit,  # noqa
                                                 optics, result.world, bounds, lights=lights, **kw)["glass"]
behind_is_sky = glass & (result.gbuffer["opaque.coverage"] < 0.5)
identity_shaded = np.where(glass[..., None], shade(straight, escaped=behind_is_sky, escaped_directions=directions),
                           result.eevee)
traced_points = np.nan_to_num(traced["position"]).transpose(2, 0, 1).astype(np.float32)
from reference_tracer import REASON_ESCAPED  # noqa: E402

traced_escaped = glass & (traced["reason"] == REASON_ESCAPED)  # the traced ray leaves to the sky
oracle_shaded = np.where((traced_valid | traced_escaped)[..., None],
                         shade(traced_points, escaped=traced_escaped, escaped_directions=traced["direction"]),
                         result.eevee)
coordinates = result.prediction["coordinates"]
# the preview's own rule: B's point where it (and, on the analytic base, the prior) has one, else EEVEE's
# refraction given the absorption EEVEE ignores
b_valid = result.prediction["valid"][0].astype(bool)
if "prior" in result.prediction:
    b_valid &= result.prediction["prior"][5] > 0.5
glass_shading = importlib.import_module("bl_ext.user_default.ssnrb.ssnrb_addon.glass_shading")
own = result.eevee * glass_shading.glass_surface(result.gbuffer, np.linalg.inv(view)[:3, 3], optics).absorbed


def preview_like(points=None, **kw):
    shaded = shade(coordinates if points is None else points, **kw)
    return np.where(b_valid[..., None], shaded, np.where(glass[..., None], own, result.eevee))


# The broken variant for the gap test: B's points moved one pixel to the right on screen (at each point's own
# depth), everything else as the preview
camera_to_world = np.linalg.inv(view)
right, forward = camera_to_world[:3, 0], -camera_to_world[:3, 2]
point_depth = np.einsum("c,chw->hw", forward, coordinates - camera_to_world[:3, 3, None, None])
one_pixel_off = preview_like(points=coordinates + right[:, None, None]
                             * (point_depth * 2.0 / (projection[0, 0] * width))[None])
without_fresnel = preview_like(fresnel=False)
without_tint = preview_like(transmittance=False)
lookup_only = np.where(inside[..., None], result.prediction["rbuffer_texture"].transpose(1, 2, 0), result.eevee)
sky = (result.gbuffer["opaque.coverage"] < 0.5) & ~glass  # where the sky itself shows


def l1(a, b, where):
    return float(np.abs(np.asarray(a) - np.asarray(b))[where].mean())


# Batch use: `blender -b scene.blend -c ssnrb preview ...` reaches the same function.
cli_code = addon._cli(["preview", "--run", str(run), "--out", str(work / "cli_preview")])
cli_files = sorted(p.name for p in (work / "cli_preview").glob("preview.*"))

# The beyond-paper hybrid B through the same preview: its fallback pixels show the object textures.
import torch  # noqa: E402

from ssnrb.ml.deploy.onnx import export_onnx
from ssnrb.ml.train.train_generator import train

torch.set_num_threads(1)
train(work / "bake" / "dataset", method="hybrid", size="xs", steps=150, out_dir=work / "hybrid_run", device="cpu",
      lr=3e-3, base="opaque", progress=False)  # the plain base its preview bounds were measured with
export_onnx(work / "hybrid_run")  # the preview runs RUN/generator.onnx (the Bake writes it; train alone does not)
hybrid = preview.run_preview(scene, str(work / "hybrid_run"), to_images=False, threads=1, compare=True)
hybrid_inside, hybrid_outside = hybrid.mask, ~hybrid.glass_mask
assert np.array_equal(hybrid.glass_mask, glass) and np.allclose(preview_images["lit"], lit, atol=1e-6)
hybrid_fallback = np.asarray(predicted_rbuffers[-1]["fallback"]).reshape(glass.shape) & glass
screen_lookup = glass & ~hybrid_fallback
# Its fallback pixels show the object textures at B's UV: against the same textures read at the traced target's
# own UV (the fallback's oracle) and at the UV straight behind the glass (its identity).
import trimesh  # noqa: E402

from ssnrb.formats.frames import load_object_textures  # noqa: E402
from ssnrb.ssnrb_addon.numpy_rbuffer import uv_lookup  # noqa: E402

dataset_manifest = json.loads((work / "bake" / "dataset" / "dataset.json").read_text())
object_textures = load_object_textures(work / "bake" / "dataset", dataset_manifest)
object_index = {entry["name"]: entry["index"] for entry in dataset_manifest["opaque_objects"]}
OPAQUE_NAMES = ("Floor", "Wall")


def uv_at_hits(hits):
    """(2,H,W) UV and (H,W) object index of tracer hits (hit_opaque_index into OPAQUE_NAMES, opaque_face, position)."""
    uv, index = np.zeros((2,) + glass.shape, np.float32), np.zeros(glass.shape, np.float32)
    for k, name in enumerate(OPAQUE_NAMES):
        obj = bpy.data.objects[name]
        triangles = world_mesh(obj)[0]
        mesh = obj.data
        loops = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("loops", loops)
        corner_uv = np.empty(len(mesh.uv_layers.active.data) * 2)
        mesh.uv_layers.active.data.foreach_get("uv", corner_uv)
        corner_uv = corner_uv.reshape(-1, 2)[loops].reshape(-1, 3, 2)
        hit = hits["valid"] & (hits["hit_opaque_index"] == k)
        faces = hits["opaque_face"][hit]
        weights = trimesh.triangles.points_to_barycentric(triangles.vertices[triangles.faces[faces]],
                                                          hits["position"][hit])
        uv[:, hit] = np.einsum("nc,nck->kn", weights, corner_uv[faces])
        index[hit] = object_index[name]
    return uv, index


straight_hits = trace_refraction(origin, directions, [], [world_mesh(bpy.data.objects[n])[0] for n in OPAQUE_NAMES])
oracle_texture = uv_lookup(object_textures, *uv_at_hits(traced))
identity_texture = uv_lookup(object_textures, *uv_at_hits(straight_hits))
hybrid_texture = np.asarray(predicted_rbuffers[-1]["rbuffer_texture"]).reshape(3, *glass.shape)
fallback_scored = hybrid_fallback & traced_valid & straight_hits["valid"]

# The compositor as the artist's F12 sees it (EEVEE at 1 TAA sample, same resolution).
scene.render.engine = "BLENDER_EEVEE"
scene.eevee.taa_render_samples = 1
scene.render.resolution_x, scene.render.resolution_y = result.composite.shape[1], result.composite.shape[0]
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

# Cycles rendered apart from the preview: F12 with the engine set to Cycles, no compositor, the same samples,
# at two seeds (their difference is the noise a match must stay within)
scene.render.engine = "CYCLES"
scene.render.use_compositing = False
scene.cycles.samples, scene.cycles.use_denoising = 64, False
separate = []
for seed in (0, 1):
    scene.cycles.seed = seed
    bpy.ops.render.render(write_still=True)
    channels = read_exr(work / "f12.exr")
    prefix = next(k for k in channels if k.endswith("Combined.R")).rsplit(".", 1)[0]
    separate.append(np.stack([channels[f"{prefix}.{c}"] for c in "RGB"], axis=-1))
whole = np.ones_like(inside)

# Scores against Cycles on the scene's glass mask ("in_glass") and, for the hybrid, on the glass
# pixels where it uses the screen lookup ("screen_lookup"); "_in_mask" is the network's own mask.
# a preview without the comparison or Cycles leaves no EEVEE or Cycles image of the earlier view behind
preview.run_preview(scene, str(run), to_images=True, threads=1, compare=False)
images_after_a_plain_preview = sorted(
    name for name in (preview.EEVEE_IMAGE, preview.CYCLES_IMAGE, preview.PREVIEW_IMAGE)
    if bpy.data.images.get(name) is not None)

print("RESULT" + json.dumps({
    "images_after_a_plain_preview": images_after_a_plain_preview,
    "cli_preview": cli_code, "cli_files": cli_files,
    "bake": sorted(bake), "blend_unchanged": before == after, "checkpoints": checkpoints,
    "bake_report": bake_report, "bake_error_size": bake_error_size, "shipped": shipped,
    "dataset_frames": len(list((work / "bake" / "dataset" / "frames").glob("0*"))),
    "mask_pixels": int(inside.sum()), "glass_pixels": int(glass.sum()), "traced_valid_pixels": int(traced_valid.sum()),
    "preview_shape": list(result.composite.shape), "warm_preview_seconds": preview_seconds,
    "identity_shaded_vs_cycles_in_glass": l1(identity_shaded, result.cycles, glass),
    "oracle_shaded_vs_cycles_in_glass": l1(oracle_shaded, result.cycles, glass),
    "without_fresnel_vs_cycles_in_glass": l1(without_fresnel, result.cycles, glass),
    "without_tint_vs_cycles_in_glass": l1(without_tint, result.cycles, glass),
    "lookup_only_vs_cycles_in_glass": l1(lookup_only, result.cycles, glass),
    "preview_vs_cycles_whole": l1(result.composite, result.cycles, np.ones_like(glass)),
    "eevee_vs_cycles_whole": l1(result.eevee, result.cycles, np.ones_like(glass)),
    "sky_over_cycles": {name: float(image[sky].mean() / result.cycles[sky].mean()) for name, image in
                        (("preview", result.composite), ("eevee", result.eevee), ("lit", lit))},
    "sky_pixels": int(sky.sum()), "slab_pixels": int(grazing_slab.sum()),
    "traced_escaped_pixels": int(traced_escaped.sum()),
    "identity_shaded_vs_cycles_traced": l1(identity_shaded, result.cycles, traced_valid),
    "oracle_shaded_vs_cycles_traced": l1(oracle_shaded, result.cycles, traced_valid),
    "preview_vs_cycles_traced": l1(result.composite, result.cycles, traced_valid), "sphere_pixels": int(tinted_sphere.sum()),
    "slab_shaded_pixels": int((grazing_slab & b_valid).sum()),
    "preview_vs_cycles_on_slab": l1(result.composite, result.cycles, grazing_slab & b_valid),
    "without_fresnel_vs_cycles_on_slab": l1(without_fresnel, result.cycles, grazing_slab & b_valid),
    "eevee_vs_cycles_on_slab": l1(result.eevee, result.cycles, grazing_slab & b_valid),
    "green_over_red_in_glass": {name: float(image[tinted_sphere][:, 1].mean()
                                            / max(image[tinted_sphere][:, 0].mean(), 1e-6))
                                for name, image in (("preview", result.composite), ("cycles", result.cycles),
                                                    ("without_tint", without_tint))},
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
    "f12_cycles_vs_separate_cycles": l1(modes["CYCLES"], separate[0], whole),
    "f12_eevee_vs_separate_cycles": l1(modes["EEVEE"], separate[0], whole),
    "f12_ssnrb_vs_separate_cycles": l1(modes["SSNRB"], separate[0], whole),
    "separate_cycles_seed_spread": l1(separate[0], separate[1], whole),
    "one_pixel_off_vs_cycles_traced": l1(one_pixel_off, result.cycles, traced_valid),
    "fallback_scored_pixels": int(fallback_scored.sum()),
    "hybrid_fallback_vs_traced_uv": l1(hybrid_texture.transpose(1, 2, 0), oracle_texture.transpose(1, 2, 0),
                                       fallback_scored),
    "identity_uv_vs_traced_uv": l1(identity_texture.transpose(1, 2, 0), oracle_texture.transpose(1, 2, 0),
                                   fallback_scored),
    "hybrid_finite": bool(np.isfinite(hybrid.composite).all()), "hybrid_mask_pixels": int(hybrid_inside.sum()),
    "hybrid_fallback_pixels": int(hybrid_fallback.sum()),
    "hybrid_vs_cycles_in_glass": l1(hybrid.composite, result.cycles, glass),
    "hybrid_valid_of_traced_valid": float((hybrid_inside & traced_valid).sum() / traced_valid.sum()),
    "hybrid_vs_cycles_screen_lookup": l1(hybrid.composite, result.cycles, screen_lookup),
    "hybrid_vs_cycles_screen_traced": l1(hybrid.composite, result.cycles, screen_lookup & traced_valid),
    "identity_shaded_vs_cycles_screen_traced": l1(identity_shaded, result.cycles, screen_lookup & traced_valid),
    "oracle_shaded_vs_cycles_screen_traced": l1(oracle_shaded, result.cycles, screen_lookup & traced_valid),
    "hybrid_vs_cycles_traced": l1(hybrid.composite, result.cycles, traced_valid),
    "identity_vs_cycles_screen_lookup": l1(identity_composite, result.cycles, screen_lookup),
    "oracle_vs_cycles_screen_lookup": l1(oracle_composite, result.cycles, screen_lookup),
    "hybrid_vs_eevee_in_mask": l1(hybrid.composite, hybrid.eevee, hybrid_inside),
    "hybrid_vs_eevee_outside_max": float(np.abs(hybrid.composite - hybrid.eevee)[hybrid_outside].max()),
}))
