"""Built-in templates and user meshes: roles, ranges, UV atlases, non-trivial glass coverage."""

import numpy as np
import pytest
from blender_scenes import export

from ssnrb.cli import main
from ssnrb.formats import contract
from ssnrb.formats.frames import read_gbuffer

EXPECTED_GLASS = {"bunny": ["Glass"], "buddha": ["GlassLens", "GlassSphere"], "hemisphere": ["Dome", "Egg"],
                  "gem": ["GemFront", "GemLarge", "GemLeft", "GemRight", "GemSmall"]}
# Share of glass pixels whose refracted path reaches an opaque surface. Paths in a stone at IOR 2.42 reflect
# inside up to 8 times (the template's Internal Reflections), and many leave through the room's open side (measured 0.53 at 48 px, 2 frames; 0.07
# when the targets ended at the first total internal reflection).
MIN_VALID = {"gem": 0.35}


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
        gbuffer = read_gbuffer(tmp_path / "data", index, manifest)
        covered = np.maximum.reduce([gbuffer[f"glass{g['slot']}.coverage"] for g in manifest["glass"]]) > 0.5
        coverages.append(covered.mean())
        valids.append(gbuffer["target.valid"][covered].mean())
    coverage, valid = float(np.mean(coverages)), float(np.mean(valids))
    print(f"{template}: glass coverage {coverage:.3f}, valid refraction {valid:.3f}")
    assert 0.03 < coverage < 0.8
    assert valid > MIN_VALID.get(template, 0.6)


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


def _cube_object(name, split_faces, gap=0.0, drop_face=False):
    """A unit cube as glTF importers leave it (every face with its own four vertices when ``split_faces``),
    each face pushed ``gap`` outward along its normal, optionally missing its top face."""
    import bpy

    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=float)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    normals = [(0, 0, -1), (0, 0, 1), (0, -1, 0), (0, 1, 0), (-1, 0, 0), (1, 0, 0)]
    if drop_face:
        quads, normals = quads[:1] + quads[2:], normals[:1] + normals[2:]
    vertices, polygons = [], []
    for quad, normal in zip(quads, normals):
        if split_faces:
            polygons.append(tuple(range(len(vertices), len(vertices) + 4)))
            vertices.extend(corners[list(quad)] + gap * np.array(normal))
        else:
            polygons.append(quad)
    if not split_faces:
        vertices = list(corners)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(v) for v in vertices], [], polygons)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def test_split_vertices_are_welded_before_the_closed_surface_check():
    import bpy

    from ssnrb.ssnrb_addon.scenes.meshes import closed_surface_problem

    bpy.ops.wm.read_homefile(use_empty=True)
    shared = _cube_object("Shared", split_faces=False)
    split = _cube_object("Split", split_faces=True)
    assert len(split.data.vertices) == 24 and len(shared.data.vertices) == 8
    assert closed_surface_problem(shared) is None
    assert closed_surface_problem(split) is None, "a glTF-style cube with split vertices is closed"
    assert closed_surface_problem(_cube_object("Holed", split_faces=True, drop_face=True)) == "4 open edge(s) (holes)"
    # Faces 1e-3 apart on a cube of diagonal 1.7 are beyond the weld tolerance (1e-5 of the diagonal): open.
    apart = closed_surface_problem(_cube_object("Apart", split_faces=True, gap=1e-3))
    assert apart is not None and "24 open edge(s)" in apart
    # Within the tolerance they are one surface.
    assert closed_surface_problem(_cube_object("Touching", split_faces=True, gap=2e-6)) is None


def test_welding_joins_groups_across_both_grids():
    from ssnrb.ssnrb_addon.scenes.meshes import welded_vertices

    # Cells of 0.2: 1 and 2 share one only in the unshifted grid, 0 and 1 only in the shifted one, 0 and 2
    # never (0.16 apart); the chain still makes them one. 3 is far away.
    positions = np.array([[0.19, 0.05, 0.05], [0.27, 0.05, 0.05], [0.35, 0.05, 0.05], [5.0, 5.0, 5.0]])
    labels = welded_vertices(positions, tolerance=0.1)
    assert labels.tolist() == [0, 0, 0, 3]
    # Every copy within the tolerance on each axis joins its original, wherever the cell borders fall.
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 10, size=(200, 3))
    copies = points + rng.uniform(-0.99e-3, 0.99e-3, size=points.shape)
    labels = welded_vertices(np.concatenate([points, copies]), tolerance=1e-3)
    assert np.array_equal(labels[:200], np.arange(200)) and np.array_equal(labels[200:], np.arange(200))


def test_an_open_import_is_refused_with_merge_advice(tmp_path, capsys):
    import bpy

    blend = tmp_path / "holed.blend"
    assert main(["scene", "new", "--template", "bunny", "--out", str(blend)]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    glass = bpy.data.objects["Glass"]
    holed = _cube_object("HoledGem", split_faces=True, drop_face=True)
    holed.location = glass.location
    holed.data.materials.append(glass.active_material)
    holed.ssnrb.role = "REFRACTIVE"
    bpy.data.objects.remove(glass)
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert export(blend, tmp_path / "out") == 1
    message = capsys.readouterr().err
    assert "'HoledGem' is not a closed surface: 4 open edge(s)" in message
    assert "coincident vertices merged" in message and "Merge by Distance" in message
