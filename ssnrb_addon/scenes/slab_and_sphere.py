"""The small scene the tests and benchmarks build: a textured floor and back wall, a glass slab
and/or sphere, a light and a camera.

It ships in the extension zip so that a test of the installed extension builds it against the
installed add-on's own modules (tests/scripts/installed_bake_preview.py).

Textures are node-procedural functions of UV so that UV, albedo and the screen
texture can be checked against each other exactly.
"""

from __future__ import annotations

import math

import bpy

from .builtin import glass_material


def _reset():
    from ..properties import ensure_attached

    ensure_attached()
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def _textured_material(name: str, texture: str, checker_scale: float = 8.0):
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    bsdf = tree.nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.6
    uv = tree.nodes.new("ShaderNodeUVMap")
    if texture == "checker":
        checker = tree.nodes.new("ShaderNodeTexChecker")
        checker.inputs["Scale"].default_value = checker_scale
        checker.inputs["Color1"].default_value = (0.9, 0.85, 0.2, 1)
        checker.inputs["Color2"].default_value = (0.1, 0.2, 0.7, 1)
        tree.links.new(uv.outputs["UV"], checker.inputs["Vector"])
        tree.links.new(checker.outputs["Color"], bsdf.inputs["Base Color"])
    else:  # smooth: a colour ramp over u and v
        split = tree.nodes.new("ShaderNodeSeparateXYZ")
        tree.links.new(uv.outputs["UV"], split.inputs[0])
        combine = tree.nodes.new("ShaderNodeCombineColor")
        tree.links.new(split.outputs["X"], combine.inputs[0])
        tree.links.new(split.outputs["Y"], combine.inputs[1])
        combine.inputs[2].default_value = 0.4
        tree.links.new(combine.outputs[0], bsdf.inputs["Base Color"])
    return material


def _gradient_world(world, horizon=(0.9, 0.75, 0.55), zenith=(0.15, 0.35, 0.9)):
    """A textured (non-uniform) sky: the view direction's height blends a warm horizon into a blue zenith."""
    tree = world.node_tree
    coordinates = tree.nodes.new("ShaderNodeTexCoord")
    split = tree.nodes.new("ShaderNodeSeparateXYZ")
    tree.links.new(coordinates.outputs["Generated"], split.inputs[0])
    ramp = tree.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].position, ramp.color_ramp.elements[1].position = 0.0, 0.6
    ramp.color_ramp.elements[0].color, ramp.color_ramp.elements[1].color = (*horizon, 1), (*zenith, 1)
    tree.links.new(split.outputs["Z"], ramp.inputs["Fac"])
    tree.links.new(ramp.outputs["Color"], tree.nodes["Background"].inputs["Color"])


def tint_with_absorption(material, colour=(0.1, 0.8, 0.2), density: float = 3.0):
    """Volume Absorption inside a glass material: the physically right tint of thick coloured glass."""
    tree = material.node_tree
    absorption = tree.nodes.new("ShaderNodeVolumeAbsorption")
    absorption.inputs["Color"].default_value = (*colour, 1)
    absorption.inputs["Density"].default_value = density
    tree.links.new(absorption.outputs[0], tree.nodes["Material Output"].inputs["Volume"])


def build_test_scene(glass=("slab", "sphere"), ior: float = 1.5, texture: str = "checker",
                     camera_location=(0.0, -7.0, 2.0), look_at=(0.0, 0.0, 0.6), orbit: bool = False,
                     ortho: bool = False, sphere_segments: int = 64, world: str = "dark", tinted: bool = False,
                     wall: float = 8.0, slab_turn: float = 0.0):
    """Build the scene in the current bpy session and return it.

    world: 'dark' (a uniform dark grey), 'sky' (a uniform sky blue) or 'gradient' (a textured sky);
    tinted: the sphere's glass absorbs (green, tint_with_absorption); wall: the back wall's height (8 covers the
    view; lower, the world shows above it and in the glass; 0, no wall); slab_turn (radians) turns the slab about z, so
    that the camera sees its face at a grazing angle. EEVEE renders it at 1 TAA sample
    (the tests' budget on software GL); the preview's samples follow that.
    """
    scene = _reset()
    scene.name = "ssnrb_test"
    floor_material = _textured_material("Floor", texture)
    bpy.ops.mesh.primitive_plane_add(size=8.0, location=(0, 0, 0))
    floor = bpy.context.object
    floor.name = "Floor"
    floor.data.materials.append(floor_material)
    if wall:
        bpy.ops.mesh.primitive_plane_add(size=8.0, location=(0, 4, wall / 2), rotation=(math.pi / 2, 0, 0))
        back = bpy.context.object
        back.scale = (1.0, wall / 8.0, 1.0)
        back.name = "Wall"
        back.data.materials.append(_textured_material("Wall", texture, checker_scale=6.0))

    if "slab" in glass:
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(-0.9, 0.0, 0.9), scale=(1.2, 0.3, 1.6),
                                        rotation=(0.0, 0.0, slab_turn))
        slab = bpy.context.object
        slab.name = "GlassSlab"
        slab.data.materials.append(glass_material("SlabGlass", ior))
        slab.ssnrb.role = "REFRACTIVE"
    if "sphere" in glass:
        bpy.ops.mesh.primitive_uv_sphere_add(segments=sphere_segments, ring_count=sphere_segments // 2,
                                             radius=0.7, location=(0.9, 0.3, 0.8))
        sphere = bpy.context.object
        sphere.name = "GlassSphere"
        bpy.ops.object.shade_smooth()
        sphere.data.materials.append(glass_material("SphereGlass", ior))
        sphere.ssnrb.role = "REFRACTIVE"
        if tinted:
            tint_with_absorption(sphere.data.materials[0])

    if "gem" in glass:  # a round brilliant (flat facets), big and tipped, where most paths reflect inside
        from . import meshes
        from .builtin import brilliant_arrays

        gem = meshes.create_mesh_object("GlassGem", *brilliant_arrays(1.0), smooth=False)
        gem.location, gem.rotation_euler = (0.0, 0.3, 1.0), (0.9, 0.2, 0.0)
        gem.data.materials.append(glass_material("GemGlass", ior))
        gem.ssnrb.role = "REFRACTIVE"

    light_data = bpy.data.lights.new("Key", type="AREA")
    light_data.energy = 400.0
    light_data.size = 2.0
    light = bpy.data.objects.new("Key", light_data)
    scene.collection.objects.link(light)
    light.location = (2.0, -3.0, 5.0)
    light.rotation_euler = (0.6, 0.0, 0.5)

    world_kind, world = world, bpy.data.worlds.new("World")
    background = world.node_tree.nodes["Background"].inputs["Color"]
    background.default_value = {"dark": (0.05, 0.05, 0.06, 1), "sky": (0.35, 0.55, 0.9, 1),
                                "gradient": (0.5, 0.5, 0.5, 1)}[world_kind]
    if world_kind == "gradient":
        _gradient_world(world)
    scene.world = world
    scene.eevee.taa_render_samples = 1

    camera_data = bpy.data.cameras.new("Camera")
    if ortho:
        camera_data.type = "ORTHO"
        camera_data.ortho_scale = 5.0
    camera = bpy.data.objects.new("Camera", camera_data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    from mathutils import Vector

    camera.location = camera_location
    camera.rotation_euler = (Vector(look_at) - Vector(camera_location)).to_track_quat("-Z", "Y").to_euler()
    if orbit:
        settings = scene.ssnrb
        settings.camera_mode = "ORBIT"
        settings.camera_target = look_at
        settings.radius_min, settings.radius_max = 6.0, 7.5
        settings.azimuth_min, settings.azimuth_max = math.radians(-30), math.radians(30)
        settings.elevation_min, settings.elevation_max = math.radians(8), math.radians(25)
    return scene


def write_test_scene(path: str, **options) -> str:
    build_test_scene(**options)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return str(path)
