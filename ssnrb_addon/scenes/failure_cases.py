"""One small .blend per known failure of screen-space refraction: the stability suite's scenes
(bench/stability.py), shared with the tests.

Each builder writes a .blend at ``path`` with bpy, from the pieces of the other scenes
(slab_and_sphere.py: textured floor and wall, light, camera;
builtin.py: glass material, templates) plus a glass prism:

- ``offscreen_scene``: a prism at the left edge of the frame, its base on the left, bends
  the rays by about 29 degrees out of the frame: 98 % of the supervised glass pixels have
  their target off-screen (held-out frames at 32²).
- ``occluded_scene``: the mirrored prism bends the rays to the right, onto a wall region
  that an opaque pillar hides from the camera. Measured on the held-out frames at 32²:
  48 % of the supervised glass pixels occluded, and 39 % off-screen (rays entering the
  prism's base face, which the camera also sees, bend left out of the frame).
- ``tir_scene``: the prism at IOR 2.0, rotated over a range where many rays are totally
  internally reflected at the second face (``target.valid == 0``): 85 % of the glass
  pixels have no target.
- ``layers_scene(path, panes)``: 1..5 tilted glass panes stacked in front of the wall.
- ``spheres_scene(path, count)``: ``count`` glass spheres in a grid in front of the wall, sized so that
  they cover about as much of the frame however many they are: what the glass layers cost per object.
- ``bunny_out_of_range_scene``: the bunny template with camera orbit and glass offsets
  widened (1.8x), to score models trained on the normal bunny beyond their ranges.
- ``bunny_path_scene``: the bunny template with a keyframed camera arc (camera mode PATH),
  glass and light fixed, for the frame-to-frame flicker of consecutive frames.
- ``template_scene``: the ``tinted`` (Volume Absorption sphere beside a clear slab), ``frosted``
  (a pane at roughness 0.3) and ``gem`` (five faceted stones at IOR 2.42) templates as they are: glass whose
  optics the refraction targets ignore, and glass where most paths reflect inside.

The prism's deviation (about 29 degrees for apex 50 degrees, IOR 1.5, over +-15 degrees
of rotation) was chosen with a 2D Snell trace; the fractions each scene actually
produces are measured from the exported ground truth (ml/refraction/strata.py) and reported by
the suite.
"""

from __future__ import annotations

import math
from pathlib import Path

CAMERA_TARGET = (0.0, 0.0, 1.2)
PRISM_APEX_DEGREES = 50.0
PRISM_DEPTH = 0.8   # apex to base, scene units
PRISM_HEIGHT = 1.6
# deviation stays ~29 degrees (no TIR) for a prism rotation of +-15 degrees around 15 degrees
PRISM_ROTATION = math.radians(15.0)
BACKDROP_SCALE = 3.0  # floor and wall 24 units wide: rays bent out of the frame still hit them
MAX_PANES = 5


def _save(path) -> str:
    import bpy

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), compress=True)
    tmp.replace(path)
    return str(path)


def _glass_prism(name: str, location, rotation_z: float, ior: float):
    """A triangular glass prism, apex towards local +x (so it bends rays towards local -x)."""
    import bmesh
    import numpy as np

    from .builtin import glass_object

    half = math.radians(PRISM_APEX_DEGREES) / 2
    base_half_width = PRISM_DEPTH * math.tan(half)
    outline = [(PRISM_DEPTH * 2 / 3, 0.0), (-PRISM_DEPTH / 3, -base_half_width), (-PRISM_DEPTH / 3, base_half_width)]
    vertices = np.array([(x, y, z) for z in (-PRISM_HEIGHT / 2, PRISM_HEIGHT / 2) for x, y in outline])
    triangles = np.array([[0, 1, 2], [3, 5, 4], [0, 3, 4], [0, 4, 1], [1, 4, 5], [1, 5, 2], [2, 5, 3], [2, 3, 0]])
    obj = glass_object(name, vertices, triangles, location, ior, smooth=False)
    mesh = bmesh.new()
    mesh.from_mesh(obj.data)
    bmesh.ops.recalc_face_normals(mesh, faces=mesh.faces)  # outward, whatever the winding above
    mesh.to_mesh(obj.data)
    mesh.free()
    obj.rotation_euler = (0.0, 0.0, rotation_z)
    return obj


def _small_orbit(scene, azimuth_degrees: float = 4.0, elevation_degrees=(3.0, 8.0), radius=(6.8, 7.2)):
    settings = scene.ssnrb
    settings.camera_mode = "ORBIT"
    settings.camera_target = CAMERA_TARGET
    settings.radius_min, settings.radius_max = radius
    settings.azimuth_min, settings.azimuth_max = math.radians(-azimuth_degrees), math.radians(azimuth_degrees)
    settings.elevation_min, settings.elevation_max = (math.radians(e) for e in elevation_degrees)


def _backdrop_scene():
    """The test scene's floor, wall, light and camera, without its glass, backdrop enlarged."""
    import bpy

    from .slab_and_sphere import build_test_scene

    scene = build_test_scene(glass=(), texture="checker", camera_location=(0.0, -7.0, 1.8), look_at=CAMERA_TARGET)
    for name in ("Floor", "Wall"):
        obj = scene.objects[name]
        obj.scale = (BACKDROP_SCALE, BACKDROP_SCALE, 1.0)
        for node in obj.data.materials[0].node_tree.nodes:  # keep the checker squares their size
            if node.type == "TEX_CHECKER":
                node.inputs["Scale"].default_value *= BACKDROP_SCALE
    bpy.context.view_layer.update()
    _small_orbit(scene)
    return scene


def _movable(obj, offset, rotation_z: float) -> None:
    from .builtin import movable

    movable(obj, offset, rotation=(0.0, 0.0, rotation_z))


def offscreen_scene(path) -> str:
    """Prism at the left frame edge bending rays out of the frame (most targets off-screen)."""
    _backdrop_scene()
    prism = _glass_prism("Prism", (-0.8, -4.0, 1.2), PRISM_ROTATION, 1.5)
    _movable(prism, (0.1, 0.1, 0.1), math.radians(12.0))
    return _save(path)


def occluded_scene(path) -> str:
    """Prism bending rays right, onto wall that an opaque pillar hides from the camera."""
    import bpy

    scene = _backdrop_scene()
    # mirrored about the view axis: pi - rotation (pi + rotation would meet the rays at another angle)
    prism = _glass_prism("Prism", (-0.6, -4.0, 1.2), math.pi - PRISM_ROTATION, 1.5)
    _movable(prism, (0.1, 0.1, 0.1), math.radians(8.0))
    # the pillar stands right of the refracted rays (which pass it at x < 0.05) and in the
    # camera's line of sight to the wall points they reach (x ~ 1.2 .. 2.8 at y = 4)
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.6, -3.0, 1.3), scale=(0.6, 0.3, 2.6))
    pillar = bpy.context.object
    pillar.name = "Pillar"
    from .builtin import _material

    pillar.data.materials.append(_material("PillarMaterial", (0.85, 0.35, 0.1)))
    scene.ssnrb.seed = 0
    return _save(path)


def tir_scene(path) -> str:
    """High-IOR prism: over its rotation range many rays are totally internally reflected."""
    _backdrop_scene()
    # at IOR 2.0 the 2D trace gives TIR below ~20 degrees of rotation and ~67 degrees of
    # deviation above: 22 +- 12 degrees mixes the two
    prism = _glass_prism("Prism", (-0.2, -4.0, 1.2), math.radians(22.0), 2.0)
    _movable(prism, (0.1, 0.1, 0.1), math.radians(12.0))
    return _save(path)


def layers_scene(path, panes: int) -> str:
    """``panes`` (1..5) tilted glass panes, 0.45 apart, overlapping in front of the wall."""
    import bpy

    from ...errors import SsnrbError
    from .builtin import glass_material

    if not 1 <= panes <= MAX_PANES:
        raise SsnrbError(f"layers_scene: panes must be 1..{MAX_PANES}, got {panes}")
    _backdrop_scene()
    for index in range(panes):
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.0, -2.5 + 0.45 * index, 1.2), scale=(1.8, 0.2, 1.8))
        pane = bpy.context.object
        pane.name = f"Pane{index}"
        # alternate the tilt so the sideways shifts of successive panes do not cancel
        pane.rotation_euler = (0.25 * (-1) ** index, 0.0, 0.45 * (-1) ** index)
        pane.data.materials.append(glass_material(f"Pane{index}Glass", 1.5))
        pane.ssnrb.role = "REFRACTIVE"
        _movable(pane, (0.05, 0.05, 0.05), math.radians(4.0))
    return _save(path)


def spheres_scene(path, count: int) -> str:
    """``count`` glass spheres (IOR 1.5) in a square-ish grid across the view, radius 0.55 / sqrt(count)."""
    import bpy

    from .builtin import glass_material

    _backdrop_scene()
    columns = math.ceil(math.sqrt(count))
    rows = math.ceil(count / columns)
    spacing = 2.4 / max(columns, rows)
    material = glass_material("SpheresGlass", 1.5)
    for index in range(count):
        row, column = divmod(index, columns)
        location = ((column - (columns - 1) / 2) * spacing, -3.0, CAMERA_TARGET[2] + (row - (rows - 1) / 2) * spacing)
        bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=0.55 / math.sqrt(count),
                                             location=location)
        sphere = bpy.context.object
        sphere.name = f"Sphere{index}"
        bpy.ops.object.shade_smooth()
        sphere.data.materials.append(material)
        sphere.ssnrb.role = "REFRACTIVE"
    return _save(path)


OUT_OF_RANGE_FACTOR = 1.8


def bunny_out_of_range_scene(path) -> str:
    """The bunny template with its camera orbit and glass offsets widened OUT_OF_RANGE_FACTOR times."""
    import bpy

    from .builtin import build_template

    scene = build_template("bunny")
    s = scene.ssnrb
    middle = (s.radius_min + s.radius_max) / 2
    half = (s.radius_max - s.radius_min) / 2 * OUT_OF_RANGE_FACTOR
    s.radius_min, s.radius_max = middle - half, middle + half
    s.azimuth_min, s.azimuth_max = s.azimuth_min * OUT_OF_RANGE_FACTOR, s.azimuth_max * OUT_OF_RANGE_FACTOR
    middle = (s.elevation_min + s.elevation_max) / 2
    half = (s.elevation_max - s.elevation_min) / 2 * OUT_OF_RANGE_FACTOR
    s.elevation_min, s.elevation_max = middle - half, middle + half
    glass = bpy.data.objects["Glass"].ssnrb
    glass.location_min = tuple(v * OUT_OF_RANGE_FACTOR for v in glass.location_min)
    glass.location_max = tuple(v * OUT_OF_RANGE_FACTOR for v in glass.location_max)
    return _save(path)


PATH_FRAMES = 24
PATH_AZIMUTH_DEGREES = (-10.0, 10.0)  # inside the bunny's training orbit (+-15 degrees)


def bunny_path_scene(path) -> str:
    """The bunny with the camera keyed on an arc inside its orbit range, one key per frame; glass and light fixed."""
    import bpy
    from mathutils import Vector

    from ..sampling import orbit_location
    from .builtin import build_template

    scene = build_template("bunny")
    s = scene.ssnrb
    target = tuple(s.camera_target)
    radius = (s.radius_min + s.radius_max) / 2
    elevation = (s.elevation_min + s.elevation_max) / 2
    camera = scene.camera
    scene.frame_start, scene.frame_end = 1, PATH_FRAMES
    for frame in range(1, PATH_FRAMES + 1):
        fraction = (frame - 1) / (PATH_FRAMES - 1)
        azimuth = math.radians(PATH_AZIMUTH_DEGREES[0] + fraction * (PATH_AZIMUTH_DEGREES[1] - PATH_AZIMUTH_DEGREES[0]))
        location = Vector(orbit_location(target, radius, azimuth, elevation))
        camera.location = location
        camera.rotation_euler = (Vector(target) - location).to_track_quat("-Z", "Y").to_euler()
        camera.keyframe_insert("location", frame=frame)
        camera.keyframe_insert("rotation_euler", frame=frame)
    s.camera_mode = "PATH"
    for obj in bpy.data.objects:  # only the camera moves: flicker is then the method's own
        obj.ssnrb.movable = False
        obj.ssnrb.variable_light = False
    return _save(path)


def template_scene(template: str, path) -> str:
    """A built-in template as it is (``tinted``: absorbing glass beside clear; ``frosted``: a rough pane; ``gem``:
    faceted stones at diamond's IOR)."""
    from .builtin import build_template

    build_template(template)
    return _save(path)


BUILDERS = {"offscreen": offscreen_scene, "occluded": occluded_scene, "tir": tir_scene,
            "bunny_out_of_range": bunny_out_of_range_scene, "bunny_path": bunny_path_scene}
BUILDERS.update({name: (lambda path, name=name: template_scene(name, path)) for name in ("tinted", "frosted", "gem")})
BUILDERS.update({f"layers{n}": (lambda path, n=n: layers_scene(path, n)) for n in (1, 2, 3, 5)})


def build_case_scene(name: str, path) -> str:
    """Write case scene ``name`` (a key of BUILDERS) to ``path`` (attaches the add-on's properties first)."""
    from ...errors import SsnrbError
    from ..properties import ensure_attached

    if name not in BUILDERS:
        raise SsnrbError(f"unknown stability case scene {name!r}; choose one of {', '.join(BUILDERS)}")
    ensure_attached()
    return BUILDERS[name](path)
