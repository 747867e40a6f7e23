"""Role Auto: glass found by its material, roles set by the user kept, old files, export's first line."""

import json

import bpy
import pytest
from blender_scenes import export, sha256

from ssnrb.errors import SsnrbError
from ssnrb.ssnrb_addon import roles
from ssnrb import ensure_registered
from ssnrb.ssnrb_addon.scenes.builtin import glass_material


def _empty_scene():
    ensure_registered()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    camera.location = (0.0, -9.0, 1.5)
    camera.rotation_euler = (1.45, 0.0, 0.0)
    light = bpy.data.objects.new("Key", bpy.data.lights.new("Key", type="POINT"))
    scene.collection.objects.link(light)
    light.location = (2.0, -3.0, 4.0)
    bpy.ops.mesh.primitive_plane_add(size=10.0)
    bpy.context.object.name = "Floor"
    bpy.context.object.data.materials.append(bpy.data.materials.new("FloorMaterial"))
    return scene


def _sphere(name, material, x):
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6, radius=0.4, location=(x, 0.0, 0.5))
    obj = bpy.context.object
    obj.name = name
    if material is not None:
        obj.data.materials.append(material)
    return obj


def _single_bsdf(name, node_type, **inputs):
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    bsdf = tree.nodes.new(node_type)
    for socket, value in inputs.items():
        bsdf.inputs[socket].default_value = value
    tree.links.new(bsdf.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    return material


def _principled(name, transmission, ior):
    material = bpy.data.materials.new(name)
    bsdf = material.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Transmission Weight"].default_value = transmission
    bsdf.inputs["IOR"].default_value = ior
    return material


def _mix_with_glass(name, other_type, factor=0.5):
    """Glass in the Mix Shader's second input, `other_type` in its first."""
    material = _single_bsdf(name, "ShaderNodeBsdfGlass", IOR=1.52)
    tree = material.node_tree
    glass = next(n for n in tree.nodes if n.type == "BSDF_GLASS")
    other = tree.nodes.new(other_type)
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs[0].default_value = factor
    tree.links.new(other.outputs[0], mix.inputs[1])
    tree.links.new(glass.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    return material


@pytest.fixture
def glass_scene():
    """Every case of the rule, one object each, all with role Auto unless the name says otherwise."""
    scene = _empty_scene()
    _sphere("GlassSphere", glass_material("SphereGlass", 1.45), -3.0)
    _sphere("RefractionSphere", _single_bsdf("Water", "ShaderNodeBsdfRefraction", IOR=1.33), -2.0)
    _sphere("ClearPrincipled", _principled("Clear", 1.0, 1.6), -1.0)
    _sphere("HalfPrincipled", _principled("Frosted", 0.5, 1.5), 0.0)
    _sphere("Bare", None, 1.0)
    _sphere("FresnelGlass", _mix_with_glass("GlassAndGlossy", "ShaderNodeBsdfGlossy"), 2.0)
    _sphere("ShadowTrickGlass", _mix_with_glass("GlassAndTransparent", "ShaderNodeBsdfTransparent"), 3.0)
    _sphere("PaintedGlass", _mix_with_glass("GlassAndDiffuse", "ShaderNodeBsdfDiffuse"), 4.0)
    _sphere("FactorShowsGlassOnly", _mix_with_glass("DiffuseFactorOne", "ShaderNodeBsdfDiffuse", 1.0), 5.0)
    _sphere("MarkedOpaque", glass_material("OpaqueGlass", 1.5), 6.0).ssnrb.role = "OPAQUE"
    _sphere("MarkedIgnored", glass_material("IgnoredGlass", 1.5), 7.0).ssnrb.role = "IGNORED"
    return scene


def test_auto_resolves_by_material_and_set_roles_are_kept(glass_scene):
    assert bpy.data.objects["Bare"].ssnrb.role == "AUTO", "Auto is the default role"
    found = roles.gather_roles(glass_scene)
    by_name = {g.name: g for g in found.glass}
    assert {name: (g.found_by, round(g.ior, 3)) for name, g in by_name.items()} == {
        "GlassSphere": ("Glass BSDF", 1.45),
        "RefractionSphere": ("Refraction BSDF", 1.33),
        "ClearPrincipled": ("Principled BSDF", 1.6),
        "FresnelGlass": ("Glass BSDF", 1.52),
        "ShadowTrickGlass": ("Glass BSDF", 1.52),
        "FactorShowsGlassOnly": ("Glass BSDF", 1.52),
    }
    assert found.opaque == ["Bare", "Floor", "HalfPrincipled", "MarkedOpaque", "PaintedGlass"]
    assert found.ignored == ["MarkedIgnored"]
    record = roles.resolved_role_record(found)
    assert record["MarkedOpaque"] == {"role": "opaque", "auto": False, "found_by": None}
    assert record["HalfPrincipled"] == {"role": "opaque", "auto": True, "found_by": None}
    assert record["GlassSphere"] == {"role": "refractive", "auto": True, "found_by": "Glass BSDF"}


def test_a_marked_refractive_object_is_not_reported_as_found(glass_scene):
    bpy.data.objects["GlassSphere"].ssnrb.role = "REFRACTIVE"
    found = roles.gather_roles(glass_scene)
    sphere = next(g for g in found.glass if g.name == "GlassSphere")
    assert sphere.found_by is None
    assert roles.resolved_role_record(found)["GlassSphere"]["auto"] is False
    assert "GlassSphere" not in roles.found_glass_line(found)
    assert roles.found_glass_line(found).startswith("glass found by material: ClearPrincipled (Principled BSDF")


def test_content_hash_follows_the_resolved_roles(glass_scene):
    auto_hash = roles.content_hash(glass_scene, roles.gather_roles(glass_scene))
    for obj in glass_scene.objects:  # the same roles, set by hand: the same renders, the same hash
        if obj.ssnrb.role == "AUTO" and obj.type == "MESH":
            obj.ssnrb.role = roles.resolved_role(obj)[0]
    assert roles.content_hash(glass_scene, roles.gather_roles(glass_scene)) == auto_hash
    glass_scene.objects["GlassSphere"].ssnrb.role = "AUTO"
    glass = bpy.data.materials["SphereGlass"].node_tree
    glass.links.new(glass.nodes.new("ShaderNodeBsdfDiffuse").outputs[0],
                    glass.nodes["Material Output"].inputs["Surface"])  # the material is no glass now
    changed = roles.gather_roles(glass_scene)
    assert "GlassSphere" in changed.opaque
    assert roles.content_hash(glass_scene, changed) != auto_hash


def test_open_glass_found_by_material_is_refused_naming_the_way_out():
    scene = _empty_scene()
    _sphere("GlassSphere", glass_material("SphereGlass", 1.45), 0.0)
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(0.0, 1.0, 1.0))
    bpy.context.object.name = "WindowPane"
    bpy.context.object.data.materials.append(glass_material("PaneGlass", 1.5))
    with pytest.raises(SsnrbError) as error:
        roles.gather_roles(scene)
    message = str(error.value)
    assert message.startswith("object 'WindowPane' (glass by its Glass BSDF material, role Auto) is not a closed")
    assert message.endswith("or set its SSNRB role to Opaque or Ignored")
    bpy.data.objects["WindowPane"].ssnrb.role = "OPAQUE"
    assert [g.name for g in roles.gather_roles(scene).glass] == ["GlassSphere"]


def test_files_saved_before_auto_keep_their_roles(tmp_path):
    """An older file holds the enum's number only where a role was set; an unset role reads as Auto."""
    _empty_scene()
    _sphere("SavedOpaque", glass_material("A", 1.5), -1.0).ssnrb["role"] = 0       # what Opaque was stored as
    _sphere("SavedRefractive", glass_material("B", 1.4), 0.0).ssnrb["role"] = 1    # Refractive
    _sphere("SavedIgnored", glass_material("C", 1.5), 1.0).ssnrb["role"] = 2       # Ignored
    _sphere("NeverSet", glass_material("D", 1.3), 2.0)
    path = tmp_path / "old.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert {name: bpy.data.objects[name].ssnrb.role for name in
            ("SavedOpaque", "SavedRefractive", "SavedIgnored", "NeverSet")} == {
        "SavedOpaque": "OPAQUE", "SavedRefractive": "REFRACTIVE", "SavedIgnored": "IGNORED", "NeverSet": "AUTO"}
    found = roles.gather_roles(bpy.context.scene)
    assert [(g.name, g.found_by) for g in found.glass] == [("NeverSet", "Glass BSDF"), ("SavedRefractive", None)]


def _saved(scene_builder, path):
    scene_builder()
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def test_export_of_an_unmarked_scene_names_the_found_glass_first(tmp_path, capsys):
    def build():
        _empty_scene()
        _sphere("GlassSphere", glass_material("SphereGlass", 1.45), -0.6)
        _sphere("Frosted", _principled("Frosted", 0.5, 1.5), 0.6)

    blend = _saved(build, tmp_path / "unmarked.blend")
    capsys.readouterr()
    assert export(blend, tmp_path / "data", "--no-beauty", frames=1, res=16) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "glass found by material: GlassSphere (Glass BSDF, IOR 1.45)"
    assert "1 frame(s) rendered" in lines[1]
    manifest = json.loads((tmp_path / "data" / "dataset.json").read_text())
    assert [g["name"] for g in manifest["glass"]] == ["GlassSphere"]
    assert manifest["roles"]["GlassSphere"] == {"role": "refractive", "auto": True, "found_by": "Glass BSDF"}
    assert manifest["roles"]["Frosted"] == {"role": "opaque", "auto": True, "found_by": None}


def test_export_of_a_scene_without_glass_keeps_the_clear_error(tmp_path, capsys):
    def build():
        _empty_scene()
        _sphere("Frosted", _principled("Frosted", 0.5, 1.5), 0.0)
        _sphere("MarkedOpaque", glass_material("OpaqueGlass", 1.5), 1.0).ssnrb.role = "OPAQUE"

    blend = _saved(build, tmp_path / "no_glass.blend")
    before = sha256(blend)
    capsys.readouterr()
    assert export(blend, tmp_path / "data", frames=1, res=16) == 1
    captured = capsys.readouterr()
    assert "scene 'Scene' has no refractive object: select the glass and set its role to Refractive" in captured.err
    assert "glass found" not in captured.out
    assert not (tmp_path / "data").exists()
    assert sha256(blend) == before


def test_bake_plan_and_its_scene_copy_see_the_found_glass(tmp_path):
    from ssnrb.ssnrb_addon.bake import plan_scene_bake

    scene = _empty_scene()
    _sphere("GlassSphere", glass_material("SphereGlass", 1.45), 0.0)
    heard = []
    job = plan_scene_bake(scene, str(tmp_path / "bake"), announce=heard.append)  # refused before Auto
    assert heard == ["glass found by material: GlassSphere (Glass BSDF, IOR 1.45)"]
    export_command = job.steps[0].command
    # the Bake reads no test references, so it renders none unless Test References is on
    assert export_command[export_command.index("--reference-spp") + 1] == "0"
    scene.ssnrb.bake_references = True
    with_references = plan_scene_bake(scene, str(tmp_path / "bake")).steps[0].command
    assert "--reference-spp" not in with_references
    copy = export_command[export_command.index("export") + 1]
    bpy.ops.wm.open_mainfile(filepath=copy)
    assert [(g.name, g.found_by) for g in roles.gather_roles(bpy.context.scene).glass] == [
        ("GlassSphere", "Glass BSDF")]


class _Layout:
    def __init__(self, labels):
        self.labels = labels

    def label(self, text="", **options):
        self.labels.append(text)

    def prop(self, *args, **options):
        pass

    def operator(self, *args, **options):
        pass

    def _child(self, *args, **options):
        return _Layout(self.labels)

    row = column = box = _child


def _drawn_labels(panel, obj):
    labels = []
    context = type("Context", (), {"scene": bpy.context.scene, "object": obj,
                                   "window_manager": bpy.context.window_manager})()
    panel.draw(type("PanelSelf", (), {"layout": _Layout(labels)})(), context)
    return labels


def test_panels_show_what_auto_resolved_to(glass_scene):
    from ssnrb.panels import SSNRB_PT_main, SSNRB_PT_object

    assert "Auto: refractive (Glass BSDF)" in _drawn_labels(SSNRB_PT_object, bpy.data.objects["GlassSphere"])
    assert any(text.startswith("Auto: opaque") for text in
               _drawn_labels(SSNRB_PT_object, bpy.data.objects["HalfPrincipled"]))
    assert not any(text.startswith("Auto") for text in
                   _drawn_labels(SSNRB_PT_object, bpy.data.objects["MarkedOpaque"]))
    sidebar = _drawn_labels(SSNRB_PT_main, None)
    assert "Glass objects: 6" in sidebar
    listed = [text.strip() for text in sidebar[sidebar.index("Found by material (role Auto):") + 1:][:6]]
    assert listed == ["ClearPrincipled (Principled BSDF)", "FactorShowsGlassOnly (Glass BSDF)",
                      "FresnelGlass (Glass BSDF)", "GlassSphere (Glass BSDF)",
                      "RefractionSphere (Refraction BSDF)", "ShadowTrickGlass (Glass BSDF)"]
