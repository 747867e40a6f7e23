"""Cycles refraction targets against the independent numpy tracer on the exported meshes."""

import json

import numpy as np
import pytest
from blender_meshes import world_mesh
from blender_scenes import export, write_scene
from conftest import blender45_python
from reference_tracer import REASON_TIR, trace_refraction

from ssnrb.formats import contract
from ssnrb.formats.camera import camera_ray_directions
from ssnrb.formats.frames import read_gbuffer


@pytest.mark.parametrize("glass, ior", [("slab", 1.5), ("slab", 1.33), ("sphere", 1.5), ("sphere", 1.33),
                                        ("gem", 2.4)])
def test_refraction_target_matches_independent_tracer(tmp_path, glass, ior):
    blend = write_scene(tmp_path / "scene.blend", glass=(glass,), ior=ior, orbit=True, texture="smooth")
    # the gem's targets follow up to 8 total internal reflections (the gem template's setting); the others none
    reflections = ["--tir-reflections", "8"] if glass == "gem" else []
    assert export(blend, tmp_path / "data", "--no-beauty", *reflections, frames=3, res=48) == 0
    _assert_targets_match_the_tracer(blend, tmp_path / "data", glass, ior)


EXPORT_UNDER_4_5 = """
import os, sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1], load_ui=False)
assert bpy.ops.extensions.package_install_files(filepath=sys.argv[2], repo="user_default",
                                                enable_on_install=True) == {"FINISHED"}
code = sys.modules["bl_ext.user_default.ssnrb"]._cli(["export", "--out", sys.argv[3], "--no-beauty", "--frames", "3",
                                                      "--res", "48", "--spp", "2"])
print("BLENDER", bpy.app.version_string, "EXPORT", code)
sys.stdout.flush()
os._exit(code)  # bpy 4.5 deadlocks at exit after rendering (ssnrb/__main__.py)
"""


@pytest.mark.parametrize("glass, ior", [("slab", 1.5), ("sphere", 1.5)])
def test_blender_4_5_exports_the_same_targets(tmp_path, glass, ior):
    """The installed zip exporting under bpy 4.5 LTS (no torch, its own wheels), held to the same bounds."""
    import os
    import subprocess

    from ssnrb.extension_zip import build_extension_zip

    python = blender45_python()
    blend = write_scene(tmp_path / "scene.blend", glass=(glass,), ior=ior, orbit=True, texture="smooth")
    zip_path = build_extension_zip(tmp_path / "dist", log=lambda line: None)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(BLENDER_USER_EXTENSIONS=str(tmp_path / "ext"), BLENDER_USER_CONFIG=str(tmp_path / "config"))
    done = subprocess.run([python, "-c", EXPORT_UNDER_4_5, str(blend), str(zip_path), str(tmp_path / "data")],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0 and "EXPORT 0" in done.stdout, (done.stdout[-3000:], done.stderr[-3000:])
    assert "BLENDER 4.5" in done.stdout
    manifest = json.loads((tmp_path / "data" / "dataset.json").read_text())
    assert manifest["blender_version"].startswith("4.5")
    _assert_targets_match_the_tracer(blend, tmp_path / "data", glass, ior)


def _assert_targets_match_the_tracer(blend, data, glass, ior):
    import bpy

    bpy.ops.wm.open_mainfile(filepath=str(blend))  # the meshes as rendered (the scene is static)
    glass_object = next(o for o in bpy.data.objects if o.ssnrb.role == "REFRACTIVE")
    mesh, smooth, normals = world_mesh(glass_object)
    opaque = [world_mesh(bpy.data.objects[name])[0] for name in ("Floor", "Wall")]

    within, valid_pixels, tir_pixels, tir_marked_invalid, validity_agree, glass_pixels = 0, 0, 0, 0, 0, 0
    reflected_valid = 0
    reflections = json.loads((data / "dataset.json").read_text())["settings"].get("tir_reflections", 0)
    errors = []
    for index in range(3):
        folder = contract.frame_dir(data, index)
        camera = json.loads((folder / "frame.json").read_text())["camera"]
        gbuffer = read_gbuffer(data, index, contract.read_manifest(data))
        origin, directions = camera_ray_directions(np.array(camera["view"]), np.array(camera["projection"]), 48, 48)
        covered = gbuffer["glass0.coverage"] > 0.5
        # Cycles samples within 0.005 px of the pixel centre (BOX filter 0.01); the glass layer's
        # hit point gives the exact ray, so the comparison does not amplify that jitter.
        front = np.stack([gbuffer[f"glass0.front.position.{a}"] for a in "xyz"], axis=-1)
        exact = front - origin
        exact /= np.linalg.norm(exact, axis=-1, keepdims=True)
        directions = np.where(covered[..., None], exact, directions)
        reference = trace_refraction(origin, directions, [(mesh, ior, smooth, normals)], opaque,
                                     tir_reflections=reflections)
        cycles_valid = gbuffer["target.valid"] > 0.5
        both = covered & cycles_valid & reference["valid"]
        position = np.stack([gbuffer[f"target.position.{a}"] for a in "xyz"], axis=-1)
        error = np.linalg.norm(position - np.nan_to_num(reference["position"]), axis=-1)[both]
        errors.append(error)
        within += int((error < 1e-3).sum())
        valid_pixels += int(both.sum())
        glass_pixels += int(covered.sum())
        validity_agree += int((cycles_valid == reference["valid"])[covered].sum())
        reflected_valid += int((both & (reference["reflections"] > 0)).sum())
        tir = covered & (reference["reason"] == REASON_TIR)
        tir_pixels += int(tir.sum())
        tir_marked_invalid += int((tir & ~cycles_valid).sum())
    error = np.concatenate(errors)
    print(f"{glass} IOR {ior}: {valid_pixels} valid glass pixels, {within / valid_pixels:.4f} within 1e-3, "
          f"median error {np.median(error):.2e}, validity agreement {validity_agree / glass_pixels:.4f}, "
          f"TIR pixels {tir_pixels} ({tir_marked_invalid} invalid in the export), {reflected_valid} valid after "
          f"a total internal reflection")
    # most of the gem's paths leave it upwards, to the world (escaped: no target)
    assert glass_pixels > 300 and valid_pixels > (0.2 if glass == "gem" else 0.5) * glass_pixels
    if glass == "gem":  # the stone reflects most paths inside before they leave, and the targets follow them
        assert reflected_valid > 0.3 * valid_pixels
    assert within / valid_pixels >= 0.99
    assert validity_agree / glass_pixels >= 0.99
    assert tir_marked_invalid == tir_pixels
