"""Glass optics: the beauty keeps the artist's volume tint, roles reads colour / roughness / absorption,
Cycles' absorption is exactly Beer–Lambert with the coefficient we read, and the tinted / frosted templates."""

import math

from pathlib import Path

import numpy as np
import pytest
from blender_scenes import export

from ssnrb.formats import contract
from ssnrb.formats.exr import read_exr
from ssnrb.formats.frames import read_gbuffer
from ssnrb import ensure_registered

TINT, DENSITY = (0.1, 0.8, 0.2), 3.0  # BLENDER_5_NOTES §14: Cycles G/R 1.3 clear -> 9.4 tinted


def _empty_scene(world_colour=(1.0, 1.0, 1.0)):
    import bpy

    from ssnrb.ssnrb_addon.properties import ensure_attached

    ensure_registered()
    ensure_attached()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("World")
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*world_colour, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
    scene.world = world
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    return scene


def _camera(scene, location, rotation, ortho_scale=None):
    import bpy

    data = bpy.data.cameras.new("Camera")
    if ortho_scale:
        data.type, data.ortho_scale = "ORTHO", ortho_scale
    camera = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(camera)
    camera.location, camera.rotation_euler = location, rotation
    scene.camera = camera


def _render(scene, path, width, height, spp) -> dict:
    import bpy

    from ssnrb.ssnrb_addon import blender_compat

    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.cycles.samples = spp
    blender_compat.set_multilayer_exr(lambda owner, name, value: setattr(owner, name, value),
                                      scene.render.image_settings)
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    return blender_compat.canonical_channels(read_exr(path))


def _tinted_sphere_scene():
    """A tinted glass sphere in front of a white wall, under a white world."""
    import bpy

    from ssnrb.ssnrb_addon.scenes import meshes
    from ssnrb.ssnrb_addon.scenes.builtin import _material, _quad, glass_object

    scene = _empty_scene()
    _quad("Wall", [(-8, 3, -8), (8, 3, -8), (8, 3, 8), (-8, 3, 8)], _material("Wall", (0.8, 0.8, 0.8)))
    glass_object("Glass", *meshes.uv_sphere(0.7), (0.0, 0.0, 0.0), 1.5, tint=TINT, density=DENSITY)
    _camera(scene, (0.0, -4.0, 0.0), (math.pi / 2, 0.0, 0.0))
    bpy.context.view_layer.update()
    return scene


def _instrumented_layers(scene, path, modes: dict, spp: int = 16, size: int = 32) -> dict:
    """Render ``modes`` (layer name -> SSNRB mode) of the instrumented scene in one Cycles call."""
    from ssnrb.ssnrb_addon import render_modes
    from ssnrb.ssnrb_addon import roles
    from ssnrb.ssnrb_addon.scratch import Scratch

    found = roles.gather_roles(scene)
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, found, [1.0, 1.0, 1.0])
        render_modes.instrument_world(scratch, scene)
        for layer in scene.view_layers:
            scratch.set(layer, "use", False)
        for name, mode in modes.items():
            layer = scene.view_layers.new(name)
            scratch.on_exit(lambda layer=layer: scene.view_layers.remove(layer))
            layer[render_modes.MODE_PROPERTY], layer[render_modes.SLOT_PROPERTY] = float(mode), 0.0
        scratch.set(scene.render, "film_transparent", True)
        raw = _render(scene, path, size, size, spp)
    return {name: np.stack([raw[f"{name}.Combined.{c}"] for c in "RGBA"], axis=-1) for name in modes}


def _green_over_red(image, mask) -> float:
    return float(image[..., 1][mask].mean() / image[..., 0][mask].mean())


def test_the_beauty_keeps_the_volume_tint_and_data_layers_drop_it(tmp_path):
    """Ground truth is what the artist made: the beauty (mode 0) is the untouched scene's render, Volume
    Absorption tint included, and a refraction target layer (here the albedo one) sees the bare glass, or
    its emitted values would be tinted. Measured (32², 16 spp): beauty G/R 4.79 (the uninstrumented render's,
    bit for bit); 1.00 when instrumentation dropped the volume in every mode (as it once did); the
    target-albedo layer 1.00, and 13.6 were the volume kept in every mode."""
    from ssnrb.ssnrb_addon import render_modes

    scene = _tinted_sphere_scene()
    layers = _instrumented_layers(scene, tmp_path / "layers.exr", {
        "beauty": render_modes.MODE_BEAUTY, "target_albedo": render_modes.MODE_TARGET_ALBEDO, "glass": render_modes.MODE_GLASS_FRONT})
    glass = layers["glass"][..., 3] > 0.99
    assert 100 < glass.sum() < 0.6 * glass.size
    beauty, albedo = _green_over_red(layers["beauty"], glass), _green_over_red(layers["target_albedo"], glass)
    print(f"glass pixels {glass.sum()}: beauty G/R {beauty:.2f}, target albedo G/R {albedo:.3f}")
    assert beauty > 1.5, "the beauty lost the glass's Volume Absorption tint"
    assert abs(albedo - 1.0) < 0.05, "a refraction target layer is tinted by the glass's volume"
    assert np.allclose(layers["target_albedo"][..., :3][glass], 0.8, atol=0.05)  # the wall's albedo, untinted
    scene.render.film_transparent = True  # as the instrumented render had it
    raw = _render(scene, tmp_path / "untouched.exr", 32, 32, 16)
    untouched = np.stack([raw[f"ViewLayer.Combined.{c}"] for c in "RGBA"], axis=-1)
    assert np.array_equal(layers["beauty"], untouched), "the instrumented beauty differs from the artist's render"


# -- Beer–Lambert ---------------------------------------------------------------------------------

SLAB_CASES = [  # x, mesh thickness, object scale along the view, volume node, its settings
    (-2.25, 0.25, 1.0, "absorption", {"Color": TINT, "Density": DENSITY}),
    (-1.25, 1.0, 0.5, "absorption", {"Color": TINT, "Density": DENSITY}),   # 0.5 thick through its scale
    (-0.25, 0.5, 2.0, "absorption", {"Color": TINT, "Density": DENSITY}),   # 1.0 thick through its scale
    (0.75, 1.0, 1.0, "coefficients", {"Absorption Coefficients": (2.7, 0.6, 2.4), "Scatter Coefficients": (0, 0, 0)}),
    (1.75, 0.5, 1.0, "principled", {"Color": (0.0, 0.0, 0.0), "Absorption Color": TINT, "Density": 2.0}),
]
VOLUME_NODES = {"absorption": "ShaderNodeVolumeAbsorption", "coefficients": "ShaderNodeVolumeCoefficients",
                "principled": "ShaderNodeVolumePrincipled"}
PIXELS_PER_UNIT = 10


def _slab(name, x, mesh_thickness, scale_y, kind, settings):
    """A 0.8-wide, 8-tall slab seen face on; its surface a Transparent BSDF, so light crosses it unbent."""
    import bpy

    from ssnrb.ssnrb_addon.scenes.builtin import _box_arrays
    from ssnrb.ssnrb_addon.scenes.meshes import create_mesh_object

    obj = create_mesh_object(name, *_box_arrays((0.8, mesh_thickness, 8.0)), smooth=False)
    obj.location, obj.scale = (x, 0.0, 0.0), (1.0, scale_y, 1.0)
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    output = tree.nodes["Material Output"]
    tree.links.new(tree.nodes.new("ShaderNodeBsdfTransparent").outputs[0], output.inputs["Surface"])
    volume = tree.nodes.new(VOLUME_NODES[kind])
    for socket, value in settings.items():
        default = volume.inputs[socket].default_value
        volume.inputs[socket].default_value = (*value, 1.0)[: len(default)] if hasattr(default, "__len__") else value
    tree.links.new(volume.outputs[0], output.inputs["Volume"])
    obj.data.materials.append(material)
    return obj


def test_beer_lambert_against_a_slab_of_known_thickness_exact_exp(tmp_path):
    """Cycles' light through a slab of d world units is exp(-absorption * d) with roles.glass_optics' absorption.

    Five slabs before a white world (radiance exactly 1), an orthographic camera looking through them: Volume
    Absorption density * (1 - Color), its thickness from the mesh or from the object's scale (Cycles measures
    volume distances in world space, so the scale needs no correction); Volume Coefficients as given; a pure
    absorbing Principled Volume density * (1 - sqrt(Absorption Color)). Measured at 16 spp: every slab is
    noise-free (Cycles integrates a homogeneous absorber in closed form: per-pixel std below 2e-6) and agrees
    with the formula to float32 precision (largest relative difference 4e-6); -ln(Color) instead of
    (1 - Color), say, would be off by 2.5x in red. Tolerance: 5 standard errors of the slab's mean (the noise
    at this spp, zero here) plus 2e-5 relative for float32 rounding.
    """
    import bpy

    from ssnrb.ssnrb_addon import roles

    scene = _empty_scene()
    _camera(scene, (0.0, -10.0, 0.0), (math.pi / 2, 0.0, 0.0), ortho_scale=6.0)
    slabs = [_slab(f"Slab{i}", *case) for i, case in enumerate(SLAB_CASES)]
    bpy.context.view_layer.update()
    raw = _render(scene, tmp_path / "slabs.exr", 6 * PIXELS_PER_UNIT, 24, 16)
    image = np.stack([raw[f"ViewLayer.Combined.{c}"] for c in "RGB"], axis=-1)
    assert np.allclose(image[:, 0], 1.0, atol=1e-4)  # the world beside the slabs

    for obj, (x, mesh_thickness, scale_y, kind, _) in zip(slabs, SLAB_CASES):
        column = int((x + 3.0) * PIXELS_PER_UNIT)  # the pixel holding the slab's centre line
        inside = image[:, column - 2:column + 3].reshape(-1, 3)  # 2 px clear of the slab's edges
        thickness = mesh_thickness * scale_y
        absorption = np.array(roles.glass_optics(obj)[2])
        expected = np.exp(-absorption * thickness)
        measured, standard_error = inside.mean(0), inside.std(0) / math.sqrt(len(inside))
        print(f"{kind} d={thickness}: sigma_a {absorption.round(4)}, exp(-sigma_a d) {expected.round(5)}, "
              f"Cycles {measured.round(5)} +- {standard_error.round(6)}, "
              f"relative difference {np.abs(measured / expected - 1).max():.1e}")
        assert np.all(np.abs(measured - expected) <= 5 * standard_error + 2e-5 * expected), kind
        assert np.all(inside.std(0) < 1e-5), kind  # a closed-form transmittance: float32 rounding only
    # the formula is Cycles', not another one that also darkens: (1 - c) vs -ln(c) differ 2.5x for c = 0.1
    assert np.allclose(roles.glass_optics(slabs[0])[2], DENSITY * (1 - np.array(TINT)))


# -- reading the material -------------------------------------------------------------------------

def _material(name, surface_kind, **inputs):
    import bpy

    material = bpy.data.materials.new(name)
    tree = material.node_tree
    if surface_kind != "ShaderNodeBsdfPrincipled":
        tree.nodes.remove(tree.nodes["Principled BSDF"])
        bsdf = tree.nodes.new(surface_kind)
        tree.links.new(bsdf.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    else:
        bsdf = tree.nodes["Principled BSDF"]
    for socket, value in inputs.items():
        bsdf.inputs[socket].default_value = value
    return material, bsdf


def _volume(material, kind, **inputs):
    node = material.node_tree.nodes.new(kind)
    for socket, value in inputs.items():
        node.inputs[socket].default_value = value
    return node


def _mesh_with(name, *materials):
    import bpy

    from ssnrb.ssnrb_addon.scenes import meshes

    obj = meshes.create_mesh_object(name, *meshes.uv_sphere(0.5, rings=6, segments=8))
    for material in materials:
        obj.data.materials.append(material)
    obj.ssnrb.role = "REFRACTIVE"
    bpy.context.view_layer.update()
    return obj


def test_glass_optics_reads_colour_roughness_and_absorption():
    import bpy

    from ssnrb.ssnrb_addon import roles

    _empty_scene()
    glass, bsdf = _material("Glass", "ShaderNodeBsdfGlass", Color=(0.9, 0.5, 0.2, 1.0), Roughness=0.25, IOR=1.45)
    output = glass.node_tree.nodes["Material Output"]
    absorption = _volume(glass, "ShaderNodeVolumeAbsorption", Color=(0.5, 0.6, 0.7, 1.0), Density=2.0)
    glass.node_tree.links.new(absorption.outputs[0], output.inputs["Volume"])
    colour, roughness, sigma = roles.glass_optics(_mesh_with("A", glass))
    assert np.allclose(colour, (0.9, 0.5, 0.2)) and math.isclose(roughness, 0.25, rel_tol=1e-6)
    assert np.allclose(sigma, (1.0, 0.8, 0.6))

    # a Mix Shader weighs its sides, an Add Shader adds them, a Principled Volume has its own formula
    mix = glass.node_tree.nodes.new("ShaderNodeMixShader")
    mix.inputs[0].default_value = 0.25
    add = glass.node_tree.nodes.new("ShaderNodeAddShader")
    principled = _volume(glass, "ShaderNodeVolumePrincipled", Density=4.0,
                         **{"Color": (0.5, 0.5, 0.5, 1.0), "Absorption Color": (0.25, 0.25, 0.25, 1.0)})
    links = glass.node_tree.links
    links.new(absorption.outputs[0], mix.inputs[1])
    links.new(principled.outputs[0], mix.inputs[2])
    links.new(mix.outputs[0], add.inputs[0])
    links.new(_volume(glass, "ShaderNodeVolumeScatter", Density=5.0).outputs[0], add.inputs[1])  # scatters only
    links.new(add.outputs[0], output.inputs["Volume"])
    expected = 0.75 * np.array((1.0, 0.8, 0.6)) + 0.25 * 4.0 * 0.5 * 0.5
    assert np.allclose(roles.glass_optics(bpy.data.objects["A"])[2], expected)

    # linked values cannot be read: neutral, not an error
    texture = glass.node_tree.nodes.new("ShaderNodeTexNoise")
    links.new(texture.outputs["Color"], bsdf.inputs["Color"])
    links.new(texture.outputs["Fac"], bsdf.inputs["Roughness"])
    links.new(texture.outputs["Fac"], mix.inputs[0])
    colour, roughness, sigma = roles.glass_optics(bpy.data.objects["A"])
    assert colour == (1.0, 1.0, 1.0) and roughness == 0.0 and sigma == (0.0, 0.0, 0.0)

    # Refraction BSDF: its Color; Principled (the refracting BSDF): Base Color; a second material is not read
    refraction, _ = _material("Refraction", "ShaderNodeBsdfRefraction", Color=(0.3, 0.4, 0.5, 1.0), Roughness=0.1)
    clear, _ = _material("Clear", "ShaderNodeBsdfGlass", Color=(1.0, 1.0, 1.0, 1.0))
    colour, roughness, sigma = roles.glass_optics(_mesh_with("B", refraction, clear))
    assert np.allclose(colour, (0.3, 0.4, 0.5)) and math.isclose(roughness, 0.1, rel_tol=1e-6)
    principled_glass, _ = _material("PrincipledGlass", "ShaderNodeBsdfPrincipled", **{
        "Base Color": (0.2, 0.9, 0.9, 1.0), "Transmission Weight": 1.0, "Roughness": 0.05})
    colour, roughness, _ = roles.glass_optics(_mesh_with("C", principled_glass))
    assert np.allclose(colour, (0.2, 0.9, 0.9)) and math.isclose(roughness, 0.05, rel_tol=1e-6)

    # an IOR override still reads the material; no material at all is clear glass
    obj = _mesh_with("D", refraction)
    obj.ssnrb.use_ior_override, obj.ssnrb.ior = True, 1.7
    assert np.allclose(roles.glass_optics(obj)[0], (0.3, 0.4, 0.5))
    bare = _mesh_with("E")
    bare.ssnrb.use_ior_override = True
    assert roles.glass_optics(bare) == ((1.0, 1.0, 1.0), 0.0, (0.0, 0.0, 0.0))

    # gather_roles fills GlassObject with them
    _camera(bpy.context.scene, (0.0, -5.0, 0.0), (math.pi / 2, 0.0, 0.0))
    found = {g.name: g for g in roles.gather_roles(bpy.context.scene).glass}
    assert np.allclose(found["B"].colour, (0.3, 0.4, 0.5)) and math.isclose(found["D"].ior, 1.7, rel_tol=1e-6)
    assert roles.GlassObject(slot=0, name="old", ior=1.5).absorption == (0.0, 0.0, 0.0)  # defaults for old callers


# -- the templates --------------------------------------------------------------------------------

def _signed_volume(obj) -> float:
    """The volume a triangle mesh encloses: positive when its faces are wound outwards (normals out)."""
    corners = np.array([[obj.data.vertices[i].co[:] for i in p.vertices] for p in obj.data.polygons])
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6)


@pytest.mark.parametrize("template, optics", [
    ("tinted", {"TintedSphere": {"roughness": 0.0, "tinted": True}, "ClearSlab": {"roughness": 0.0, "tinted": False}}),
    ("frosted", {"FrostedPane": {"roughness": 0.3, "tinted": False}}),
])
def test_tinted_and_frosted_templates_build_with_their_optics(tmp_path, template, optics):
    import bpy

    from ssnrb.ssnrb_addon.scenes.failure_cases import build_case_scene
    from ssnrb.ssnrb_addon import roles
    from ssnrb.ssnrb_addon.scenes.builtin import BUILDERS, TEMPLATES

    assert template in TEMPLATES and template in BUILDERS
    blend = build_case_scene(template, tmp_path / f"{template}.blend")  # the stability suite's case scene
    bpy.ops.wm.open_mainfile(filepath=blend)
    scene = bpy.context.scene
    found = roles.gather_roles(scene)  # closed glass, camera, ranges: what export checks first
    assert {g.name for g in found.glass} == set(optics)
    assert scene.ssnrb.camera_mode == "ORBIT" and scene.ssnrb.radius_min < scene.ssnrb.radius_max
    assert any(bpy.data.objects[name].ssnrb.movable for name in optics)
    for glass in found.glass:
        expected = optics[glass.name]
        assert math.isclose(glass.ior, 1.5, rel_tol=1e-6)
        assert math.isclose(glass.roughness, expected["roughness"], rel_tol=1e-6, abs_tol=1e-9)
        assert glass.colour == (1.0, 1.0, 1.0)
        assert (min(glass.absorption) > 0.3) == expected["tinted"] and (max(glass.absorption) > 0) == expected["tinted"]
        assert _signed_volume(bpy.data.objects[glass.name]) > 0, f"{glass.name} is wound inwards"
    if template == "tinted":
        assert max(scene.world.node_tree.nodes["Background"].inputs["Color"].default_value[:3]) > 0.2

    assert export(Path(blend), tmp_path / "data", "--no-beauty", frames=2, res=32) == 0
    manifest = contract.read_manifest(tmp_path / "data")
    for index in contract.done_frames(manifest):
        gbuffer = read_gbuffer(tmp_path / "data", index, manifest)
        for glass in manifest["glass"]:
            covered = gbuffer[f"glass{glass['slot']}.coverage"] > 0.5
            assert covered.mean() > 0.02, f"{glass['name']} barely in frame {index}"
            assert gbuffer["target.valid"][covered].mean() > 0.6
