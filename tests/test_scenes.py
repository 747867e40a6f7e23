"""Built-in templates and user meshes: roles, ranges, UV atlases, non-trivial glass coverage."""

import numpy as np
import pytest
from blender_scenes import export

from ssnrb.cli import main
from ssnrb.formats import contract
from ssnrb.formats.exr import read_exr

EXPECTED_GLASS = {"bunny": ["Glass"], "buddha": ["GlassLens", "GlassSphere"], "hemisphere": ["Dome", "Egg"]}


@pytest.mark.parametrize("template", sorted(EXPECTED_GLASS))
def test_template_builds_and_exports_two_frames(tmp_path, template, capsys):
    import bpy

    blend = tmp_path / f"{template}.blend"
    assert main(["scene", "new", "--template", template, "--out", str(blend)]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    glass = sorted(o.name for o in scene.objects if o.ssnrb.role == "REFRACTIVE")
    assert glass == EXPECTED_GLASS[template]
    assert scene.ssnrb.camera_mode == "ORBIT" and scene.ssnrb.radius_min < scene.ssnrb.radius_max
    assert any(o.ssnrb.movable for o in scene.objects)
    model = scene.objects["Model"]
    assert model["ssnrb_atlas_charts"] > 10, "the atlas must be discontinuous"
    assert sorted(layer.name for layer in model.data.uv_layers) == ["atlas", "smooth"]
    assert all(image.packed_file is not None for image in bpy.data.images if image.source == "FILE")

    assert export(blend, tmp_path / "data", "--no-beauty", frames=2, res=48) == 0
    manifest = contract.read_manifest(tmp_path / "data")
    coverages, valids = [], []
    for index in contract.done_frames(manifest):
        gbuffer = read_exr(contract.frame_dir(tmp_path / "data", index) / contract.GBUFFER_FILE)
        covered = np.maximum.reduce([gbuffer[f"glass{g['slot']}.coverage"] for g in manifest["glass"]]) > 0.5
        coverages.append(covered.mean())
        valids.append(gbuffer["target.valid"][covered].mean())
    coverage, valid = float(np.mean(coverages)), float(np.mean(valids))
    print(f"{template}: glass coverage {coverage:.3f}, valid refraction {valid:.3f}")
    assert 0.03 < coverage < 0.8
    assert valid > 0.6


def test_user_obj_without_uvs_gets_an_atlas(tmp_path):
    import bpy
    import trimesh

    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4)
    path = tmp_path / "torus.obj"
    mesh.export(path)
    blend = tmp_path / "mine.blend"
    assert main(["scene", "new", "--template", "bunny", "--model", str(path), "--out", str(blend)]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    model = bpy.data.objects["Model"]
    assert len(model.data.vertices) == len(mesh.vertices)
    assert model["ssnrb_atlas_charts"] >= 2
    size = np.ptp(np.array([v.co[:] for v in model.data.vertices]), axis=0).max()
    assert abs(size - 1.8) < 1e-4, "the model is fitted into the template's slot"


def test_broken_inputs_are_named(tmp_path, capsys):
    import bpy

    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    assert main(["scene", "new", "--model", str(empty), "--out", str(tmp_path / "x.blend")]) == 1
    assert "empty.obj holds no triangles" in capsys.readouterr().err
    assert not (tmp_path / "x.blend").exists()
    assert main(["scene", "new", "--model", str(tmp_path / "missing.obj"), "--out", str(tmp_path / "x.blend")]) == 1
    assert "missing.obj not found" in capsys.readouterr().err

    blend = tmp_path / "open_glass.blend"
    assert main(["scene", "new", "--template", "bunny", "--out", str(blend)]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    glass = bpy.data.objects["Glass"]
    import bmesh

    editable = bmesh.new()
    editable.from_mesh(glass.data)
    editable.faces.ensure_lookup_table()
    bmesh.ops.delete(editable, geom=[editable.faces[0]], context="FACES_ONLY")
    editable.to_mesh(glass.data)
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert export(blend, tmp_path / "out") == 1
    assert "'Glass' is not a closed surface: 3 open edge(s)" in capsys.readouterr().err
