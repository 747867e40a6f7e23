"""The built-in scenes, modelled on the paper's test scenes (bunny, buddha, hemisphere), and three an artist
knows from glass: tinted (Beer–Lambert through a coloured sphere beside a clear slab), frosted (a rough pane)
and gem (faceted stones at diamond's IOR, where most rays reflect inside before they leave).

Each is procedural: meshes from Blender primitives and numpy, textures made here or
shipped by scikit-image, roles and variation ranges set, so `scene new` and the demo
need nothing from the network or the user's disk.
"""

from __future__ import annotations

import math

import bpy
import numpy as np
from mathutils import Vector

from ...errors import SsnrbError
from ...vocabulary import SCENE_TEMPLATES
from . import meshes, textures

TEMPLATES = SCENE_TEMPLATES
BOX = 4.0  # Cornell box edge length, floor at z = 0, open towards -Y


def _material(name: str, colour=(0.8, 0.8, 0.8), image=None, roughness: float = 0.6):
    material = bpy.data.materials.new(name)
    bsdf = material.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = roughness
    if image is not None:
        node = material.node_tree.nodes.new("ShaderNodeTexImage")
        node.image = image
        node.interpolation = "Closest" if image.name.startswith("checker") else "Linear"
        material.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    return material


def glass_material(name: str, ior: float, roughness: float = 0.0, tint=None, density: float = 0.0):
    """A Glass BSDF (perfectly smooth unless ``roughness``): what an artist would use, and what the IOR
    and the optics are read from (roles.glass_optics). ``tint`` with ``density`` adds a Volume Absorption
    of that colour, absorbing density * (1 - tint) per unit of path inside the glass."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    glass = tree.nodes.new("ShaderNodeBsdfGlass")
    glass.inputs["IOR"].default_value = ior
    glass.inputs["Roughness"].default_value = roughness
    output = tree.nodes["Material Output"]
    tree.links.new(glass.outputs[0], output.inputs["Surface"])
    if tint is not None:
        volume = tree.nodes.new("ShaderNodeVolumeAbsorption")
        volume.inputs["Color"].default_value = (*tint, 1.0)
        volume.inputs["Density"].default_value = density
        tree.links.new(volume.outputs[0], output.inputs["Volume"])
    return material


def _quad(name, corners, material, uv_repeat=1.0):
    vertices = np.array(corners, dtype=np.float64)
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * uv_repeat
    obj = meshes.create_mesh_object(name, vertices, triangles, {"UVMap": uv[triangles]}, smooth=False)
    obj.data.materials.append(material)
    return obj


def cornell_box(back_image=None, floor_squares: int = 8):
    h = BOX / 2
    floor = _material("Floor", image=textures.checker_image("checker_floor", floor_squares))
    _quad("Floor", [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)], floor)
    _quad("Ceiling", [(-h, h, BOX), (h, h, BOX), (h, -h, BOX), (-h, -h, BOX)], _material("Ceiling", (0.8, 0.8, 0.8)))
    back = _material("Back", image=back_image) if back_image is not None else _material("Back", (0.75, 0.75, 0.7))
    _quad("Back", [(-h, h, 0), (h, h, 0), (h, h, BOX), (-h, h, BOX)], back)
    _quad("Left", [(-h, -h, 0), (-h, h, 0), (-h, h, BOX), (-h, -h, BOX)], _material("Red", (0.7, 0.08, 0.06)))
    _quad("Right", [(h, h, 0), (h, -h, 0), (h, -h, BOX), (h, h, BOX)], _material("Green", (0.1, 0.6, 0.12)))


def _suzanne_arrays(subdivisions: int = 1):
    bpy.ops.mesh.primitive_monkey_add(size=1.0)
    obj = bpy.context.object
    modifier = obj.modifiers.new("subdivide", "SUBSURF")
    modifier.levels = modifier.render_levels = subdivisions
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).to_mesh()
    mesh.calc_loop_triangles()
    vertices = np.array([v.co[:] for v in mesh.vertices])
    triangles = np.array([t.vertices[:] for t in mesh.loop_triangles])
    obj.evaluated_get(depsgraph).to_mesh_clear()
    bpy.data.objects.remove(obj)
    # Suzanne faces -Y in Blender; stand her up on the floor facing the camera.
    return vertices, triangles


def _torus_arrays(major=0.55, minor=0.22, rings=48, sides=24):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, rings, endpoint=False), np.linspace(0, 2 * np.pi, sides, endpoint=False),
                       indexing="ij")
    x = (major + minor * np.cos(v)) * np.cos(u)
    z = (major + minor * np.cos(v)) * np.sin(u)
    y = minor * np.sin(v)
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    index = lambda i, j: (i % rings) * sides + j % sides  # noqa: E731
    triangles = []
    for i in range(rings):
        for j in range(sides):
            a, b, c, d = index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1)
            triangles += [[a, b, c], [a, c, d]]
    return vertices, np.array(triangles)


def textured_model(name: str, vertices, triangles, centre, size, image, corner_uvs=None, uv_variant="atlas"):
    """A model with two UV maps: an xatlas atlas (many charts) and a smooth projection."""
    vertices = meshes.fit_into_box(np.asarray(vertices, dtype=np.float64), centre, size)
    atlas, charts = meshes.xatlas_corner_uvs(vertices, triangles)
    uv_maps = {"atlas": atlas, "smooth": meshes.spherical_corner_uvs(vertices, triangles)}
    if corner_uvs is not None:
        uv_maps = {"file": corner_uvs, **uv_maps}
    obj = meshes.create_mesh_object(name, vertices, triangles, uv_maps, smooth=True)
    chosen = "file" if corner_uvs is not None and uv_variant == "atlas" else uv_variant
    if chosen not in obj.data.uv_layers:
        raise SsnrbError(f"unknown UV variant {uv_variant!r}: use atlas or smooth")
    obj.data.uv_layers[chosen].active_render = True
    obj.data.uv_layers.active = obj.data.uv_layers[chosen]
    obj["ssnrb_atlas_charts"] = charts
    obj.data.materials.append(_material(f"{name}Material", image=image, roughness=0.5))
    return obj


def glass_object(name, vertices, triangles, location, ior, smooth=True, **optics):
    """A refractive mesh object with its own glass material (optics: glass_material's roughness, tint, density)."""
    obj = meshes.create_mesh_object(name, vertices, triangles, smooth=smooth)
    obj.location = location
    obj.data.materials.append(glass_material(f"{name}Glass", ior, **optics))
    obj.ssnrb.role = "REFRACTIVE"
    return obj


def _box_arrays(size):
    """A closed box of edge lengths ``size`` centred on the origin, its triangles wound outwards."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]) * np.asarray(size)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    triangles = []
    for a, b, c, d in quads:
        for triangle in ([a, b, c], [a, c, d]):
            p = corners[triangle]
            if np.dot(np.cross(p[1] - p[0], p[2] - p[0]), p.mean(0)) < 0:  # faces the centre: turn it round
                triangle = triangle[::-1]
            triangles.append(triangle)
    return corners, np.array(triangles)


def movable(obj, offset, rotation=(0.0, 0.0, 0.0)):
    s = obj.ssnrb
    s.movable = True
    s.location_min, s.location_max = tuple(-o for o in offset), tuple(offset)
    s.rotation_min, s.rotation_max = tuple(-r for r in rotation), tuple(rotation)


def area_light(name, location, energy, size=1.2, variable=None):
    data = bpy.data.lights.new(name, type="AREA")
    data.energy, data.size = energy, size
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = location
    obj.rotation_euler = (Vector((0, 0, 1.2)) - Vector(location)).to_track_quat("-Z", "Y").to_euler()
    if variable:
        s = obj.ssnrb
        s.variable_light = True
        s.energy_min, s.energy_max = variable["energy"]
        s.color_min, s.color_max = variable["color"]
    return obj


def camera_and_orbit(scene, target=(0.0, 0.0, 1.2), radius=(6.5, 7.5), azimuth=15.0, elevation=(4.0, 14.0),
                     lens: float = 50.0):
    data = bpy.data.cameras.new("Camera")
    data.lens = lens
    camera = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    location = Vector(target) + Vector((0.0, -sum(radius) / 2, 1.0))
    camera.location = location
    camera.rotation_euler = (Vector(target) - location).to_track_quat("-Z", "Y").to_euler()
    s = scene.ssnrb
    s.camera_mode = "ORBIT"
    s.camera_target = target
    s.radius_min, s.radius_max = radius
    s.azimuth_min, s.azimuth_max = math.radians(-azimuth), math.radians(azimuth)
    s.elevation_min, s.elevation_max = math.radians(elevation[0]), math.radians(elevation[1])


def _model_source(model_path):
    if model_path is None:
        vertices, triangles = _suzanne_arrays()
        return vertices, triangles, None
    return meshes.load_mesh_file(model_path)


def _model_image(texture_path, squares):
    return textures.load_image(texture_path) if texture_path else textures.checker_image(f"checker{squares}", squares)


def build_bunny(model=None, texture=None, uv_variant="atlas"):
    cornell_box(back_image=textures.photo_or_checker("astronaut.png"))
    vertices, triangles, uvs = _model_source(model)
    textured_model("Model", vertices, triangles, (0.45, 0.55, 0.0), 1.8, _model_image(texture, 32), uvs, uv_variant)
    glass = glass_object("Glass", *meshes.uv_sphere(0.7, scale=(1.0, 1.0, 1.2)), (-0.2, -0.7, 1.0), 1.5)
    movable(glass, (0.45, 0.3, 0.3), rotation=(0.0, 0.0, math.pi))
    area_light("Light", (0.0, -0.6, 3.8), 250.0,
               variable={"energy": (150.0, 400.0), "color": ((1.0, 0.85, 0.7), (0.8, 0.9, 1.0))})


def build_buddha(model=None, texture=None, uv_variant="atlas"):
    cornell_box(back_image=textures.photo_or_checker("coffee.png"))
    vertices, triangles, uvs = _model_source(model)
    textured_model("Model", vertices, triangles, (-0.7, 0.7, 0.0), 1.7, _model_image(texture, 24), uvs, uv_variant)
    textured_model("Torus", *_torus_arrays(), (0.8, 0.6, 0.0), 1.4, textures.photo_or_checker("chelsea.png", 16),
                   None, uv_variant)
    sphere = glass_object("GlassSphere", *meshes.uv_sphere(0.6), (-0.2, -0.5, 1.0), 1.5)
    movable(sphere, (0.4, 0.2, 0.3))
    lens = glass_object("GlassLens", *meshes.uv_sphere(0.5, scale=(1.0, 0.55, 1.3)), (0.35, -0.9, 1.1), 1.45)
    lens.rotation_euler = (0.0, 0.0, 0.5)
    movable(lens, (0.3, 0.15, 0.3), rotation=(0.3, 0.3, 0.5))
    area_light("Light", (0.0, -0.5, 3.8), 250.0,
               variable={"energy": (120.0, 400.0), "color": ((1.0, 0.8, 0.65), (0.75, 0.85, 1.0))})


def build_hemisphere(model=None, texture=None, uv_variant="atlas"):
    h = BOX
    _quad("Floor", [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)],
          _material("Floor", image=textures.checker_image("checker_floor", 16)), uv_repeat=1.0)
    _quad("Back", [(-h, h * 0.6, 0), (h, h * 0.6, 0), (h, h * 0.6, h), (-h, h * 0.6, h)],
          _material("Back", image=textures.photo_or_checker("rocket.jpg")))
    vertices, triangles, uvs = _model_source(model)
    model_object = textured_model("Model", vertices, triangles, (0.35, 0.35, 0.0), 1.0, _model_image(texture, 24),
                                  uvs, uv_variant)
    movable(model_object, (0.0, 0.0, 0.0), rotation=(0.0, 0.0, math.pi))
    dome = glass_object("Dome", *meshes.hemisphere_shell(1.7, 0.08), (0.0, 0.0, 0.0), 1.5)
    movable(dome, (0.3, 0.3, 0.0))
    glass_object("Egg", *meshes.uv_sphere(0.3, scale=(1.0, 1.0, 1.35)), (-0.55, -0.45, 0.42), 1.33)
    area_light("Key", (2.0, -2.5, 4.5), 600.0, size=2.0,
               variable={"energy": (400.0, 900.0), "color": ((1.0, 0.9, 0.8), (0.9, 0.95, 1.0))})
    fill = bpy.data.lights.new("Fill", type="POINT")
    fill.energy = 150.0
    fill_object = bpy.data.objects.new("Fill", fill)
    bpy.context.scene.collection.objects.link(fill_object)
    fill_object.location = (-3.0, -2.0, 2.5)


def _open_stage(back_image, squares: int = 16):
    """A checker floor and a textured back wall, open above and to the sides, so the world shows around them."""
    h = BOX
    _quad("Floor", [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)],
          _material("Floor", image=textures.checker_image("checker_floor", squares)))
    _quad("Back", [(-h, h * 0.6, 0), (h, h * 0.6, 0), (h, h * 0.6, 2.2), (-h, h * 0.6, 2.2)],
          _material("Back", image=back_image))


TINT = (0.2, 0.75, 0.3)  # green bottle glass: absorbs density * (1 - TINT) per unit, red and blue most
TINT_DENSITY = 1.5       # through the sphere's 1.3 diameter: red and blue keep ~20 %, green ~60 %


def build_tinted(model=None, texture=None, uv_variant="atlas"):
    """Coloured glass: a thick tinted sphere (deep at its centre, pale at its rim) beside a clear slab."""
    _open_stage(textures.photo_or_checker("chelsea.png", 16))
    vertices, triangles, uvs = _model_source(model)
    textured_model("Model", vertices, triangles, (0.55, 0.75, 0.0), 1.4, _model_image(texture, 24), uvs, uv_variant)
    sphere = glass_object("TintedSphere", *meshes.uv_sphere(0.65), (-0.5, -0.5, 0.67), 1.5, tint=TINT,
                          density=TINT_DENSITY)
    movable(sphere, (0.3, 0.2, 0.1))
    slab = glass_object("ClearSlab", *_box_arrays((0.9, 0.25, 1.3)), (0.75, -0.7, 0.67), 1.5, smooth=False)
    slab.rotation_euler = (0.0, 0.0, 0.35)
    movable(slab, (0.2, 0.15, 0.0), rotation=(0.0, 0.0, 0.4))
    area_light("Key", (2.0, -2.5, 4.0), 500.0, size=2.0,
               variable={"energy": (300.0, 700.0), "color": ((1.0, 0.9, 0.8), (0.9, 0.95, 1.0))})


FROSTED_ROUGHNESS = 0.3


def build_frosted(model=None, texture=None, uv_variant="atlas"):
    """Frosted glass: a rough pane standing well in front of a fine checker wall, which it blurs."""
    cornell_box(back_image=textures.checker_image("checker_back", 16))
    vertices, triangles, uvs = _model_source(model)
    textured_model("Model", vertices, triangles, (0.5, 1.0, 0.0), 1.5, _model_image(texture, 24), uvs, uv_variant)
    pane = glass_object("FrostedPane", *_box_arrays((1.8, 0.1, 1.6)), (-0.1, -0.6, 0.82), 1.5, smooth=False,
                        roughness=FROSTED_ROUGHNESS)
    pane.rotation_euler = (0.0, 0.0, 0.2)
    movable(pane, (0.3, 0.2, 0.0), rotation=(0.0, 0.0, 0.3))
    area_light("Light", (0.0, -0.6, 3.8), 250.0,
               variable={"energy": (150.0, 400.0), "color": ((1.0, 0.85, 0.7), (0.8, 0.9, 1.0))})


DIAMOND_IOR = 2.42
GEM_TIR_REFLECTIONS = 8  # what real-time gem shaders trace inside a stone


def brilliant_arrays(radius: float, facets: int = 16, crown: float = 0.16, pavilion: float = 0.43,
                     table: float = 0.56):
    """A round brilliant, simplified: a ``facets``-sided girdle of ``radius``, a flat table (``table`` x radius
    wide) ``crown`` x diameter above it, a pavilion down to a point ``pavilion`` x diameter below it; flat
    facets, triangles wound outwards, the girdle at z = 0."""
    angles = np.linspace(0.0, 2 * np.pi, facets, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(facets)], axis=1)
    girdle = ring * radius
    top = ring * radius * table + np.array([0.0, 0.0, crown * 2 * radius])
    vertices = np.concatenate([girdle, top, [[0.0, 0.0, crown * 2 * radius], [0.0, 0.0, -pavilion * 2 * radius]]])
    table_centre, culet = 2 * facets, 2 * facets + 1
    triangles = []
    for i in range(facets):
        j = (i + 1) % facets
        triangles += [[i, j, facets + j], [i, facets + j, facets + i],  # crown facets
                      [facets + i, facets + j, table_centre],         # table
                      [i, culet, j]]                                  # pavilion
    triangles = np.array(triangles)
    centre = vertices.mean(axis=0)
    corners = vertices[triangles]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    inward = np.einsum("ij,ij->i", normals, corners.mean(axis=1) - centre) < 0
    triangles[inward] = triangles[inward][:, ::-1]
    return vertices, triangles


GEMS = (  # (name, girdle radius, location, tilt about x, about y): one table up, others tipped toward the camera
    ("GemLarge", 0.42, (0.0, 0.0, 0.62), 0.0, 0.0),
    ("GemLeft", 0.3, (-0.95, 0.25, 0.5), 0.9, 0.3),
    ("GemRight", 0.3, (0.95, 0.2, 0.5), 1.1, -0.4),
    ("GemFront", 0.22, (-0.35, -0.8, 0.35), 1.3, 0.2),
    ("GemSmall", 0.2, (0.55, -0.75, 0.3), 0.4, 0.8),
)


def build_gem(model=None, texture=None, uv_variant="atlas"):
    """Jewellery: five faceted stones at diamond's IOR on a checker floor in the Cornell box (a closed room, so
    the paths that leave a stone reach a wall, as they do in a shop window or a room)."""
    cornell_box(back_image=textures.photo_or_checker("coffee.png", 16), floor_squares=24)
    vertices, triangles, uvs = _model_source(model)
    textured_model("Model", vertices, triangles, (0.0, 1.2, 0.0), 1.2, _model_image(texture, 24), uvs, uv_variant)
    bpy.context.scene.ssnrb.tir_reflections = GEM_TIR_REFLECTIONS  # most paths reflect inside a stone
    for name, radius, location, tilt_x, tilt_y in GEMS:
        gem = glass_object(name, *brilliant_arrays(radius), location, DIAMOND_IOR, smooth=False)
        gem.rotation_euler = (tilt_x, tilt_y, 0.0)
        movable(gem, (0.1, 0.1, 0.05), rotation=(0.3, 0.3, 0.6))
    area_light("Key", (1.5, -2.5, 3.5), 400.0, size=1.0,
               variable={"energy": (250.0, 600.0), "color": ((1.0, 0.95, 0.9), (0.9, 0.95, 1.0))})


BUILDERS = {"bunny": build_bunny, "buddha": build_buddha, "hemisphere": build_hemisphere, "tinted": build_tinted,
            "frosted": build_frosted, "gem": build_gem}
# Open scenes show their world: a sky-grey one there, lighting the glass's reflections too.
WORLD_COLOURS = {"tinted": (0.35, 0.4, 0.48)}
ORBITS = {"hemisphere": {"target": (0.0, 0.0, 0.8), "radius": (5.0, 6.0), "azimuth": 30.0, "elevation": (10.0, 25.0)},
          "tinted": {"target": (0.0, 0.0, 0.7), "radius": (5.0, 6.0), "azimuth": 25.0, "elevation": (8.0, 22.0)},
          "gem": {"target": (0.0, 0.0, 0.45), "radius": (3.6, 4.4), "azimuth": 30.0, "elevation": (15.0, 35.0)}}


def build_template(template: str, model: str | None = None, texture: str | None = None, uv_variant: str = "atlas"):
    if template not in BUILDERS:
        raise SsnrbError(f"unknown template {template!r}: choose one of {', '.join(TEMPLATES)}")
    if model is not None:
        meshes.load_mesh_file(model)  # fail on a bad file before building anything
    from ..properties import ensure_attached

    ensure_attached()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.name = template
    world = bpy.data.worlds.new("World")
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*WORLD_COLOURS.get(template,
                                                                                          (0.02, 0.02, 0.025)), 1)
    scene.world = world
    BUILDERS[template](model=model, texture=texture, uv_variant=uv_variant)
    camera_and_orbit(scene, **ORBITS.get(template, {}))
    scene.render.engine = "CYCLES"
    return scene


def template_with_roles(template: str):
    """Build ``template`` in this Blender: (the scene, its roles, its SceneBounds), what a bench or a test that
    previews or renders the template starts from."""
    from ...formats.frames import SceneBounds
    from .. import roles as roles_module

    scene = build_template(template)
    roles = roles_module.gather_roles(scene)
    box = roles_module.scene_bounds(scene, roles)
    return scene, roles, SceneBounds(tuple(box["min"]), tuple(box["max"]))


def write_template(template: str, out: str, **options) -> str:
    from pathlib import Path

    path = Path(out)
    if path.suffix != ".blend":
        raise SsnrbError(f"--out {out}: the scene file must end in .blend")
    path.parent.mkdir(parents=True, exist_ok=True)
    build_template(template, **options)
    tmp = path.with_name(f".{path.name}.tmp.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), compress=True)
    tmp.replace(path)
    return str(path)
