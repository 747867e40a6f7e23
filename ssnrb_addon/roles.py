"""Gather the scene's roles and variation ranges into plain data, validating as we go.

Every problem is found here, before the first render, and named with the object and
the fix.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field

import bpy
import numpy as np
from mathutils import Vector

from ..errors import SsnrbError
from .scenes.meshes import closed_surface_problem

IOR_SOCKET_BSDFS = ("BSDF_GLASS", "BSDF_REFRACTION", "BSDF_PRINCIPLED")


@dataclass
class GlassObject:
    slot: int
    name: str
    ior: float
    found_by: str | None = None  # the BSDF that made an Auto object glass; None when marked Refractive
    # Optics of its first material (glass_optics): transmission colour of one interface, the refracting
    # BSDF's roughness, and the volume's absorption coefficient per world unit (T = exp(-absorption * d)).
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    roughness: float = 0.0
    absorption: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def stable_id(self) -> str:
        return "glass:" + self.name


@dataclass
class SceneRoles:
    camera: bpy.types.Object
    glass: list[GlassObject]
    opaque: list[str]          # names; object index = position + 1
    lights: list[str]
    ignored: list[str]
    variation: dict = field(default_factory=dict)
    auto: list[str] = field(default_factory=list)  # objects whose role is Auto, resolved by their material

    def opaque_index(self, name: str) -> int:
        return self.opaque.index(name) + 1


def _active_output(material: bpy.types.Material):
    """The material's active Material Output node (None: no node tree or no output)."""
    tree = material.node_tree
    if tree is None:
        return None
    outputs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output] or \
              [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"]
    return outputs[0] if outputs else None


def _surface_node(material: bpy.types.Material):
    """The node linked to the active material output's Surface input (None: no node tree, nothing linked)."""
    output = _active_output(material)
    if output is None or not output.inputs["Surface"].is_linked:
        return None
    return output.inputs["Surface"].links[0].from_node


def _surface_bsdfs(material: bpy.types.Material):
    """BSDF nodes reachable upstream of the active material output's Surface input."""
    surface = _surface_node(material)
    if surface is None:
        return []
    found, queue, seen = [], [surface], set()
    while queue:
        node = queue.pop(0)
        if node.name in seen:
            continue
        seen.add(node.name)
        if node.type.startswith("BSDF_"):
            found.append(node)
        for socket in node.inputs:
            if socket.type == "SHADER":
                queue.extend(link.from_node for link in socket.links)
    return found


FULL_TRANSMISSION = 0.999
REFRACTING_BSDF_NAMES = {"BSDF_GLASS": "Glass BSDF", "BSDF_REFRACTION": "Refraction BSDF",
                         "BSDF_PRINCIPLED": "Principled BSDF"}
# Closures that may sit beside a refracting BSDF in a Mix or Add Shader and still leave the surface
# see-through: the reflection layer of Fresnel-mixed glass and the Transparent BSDF of the shadow-ray trick.
SEE_THROUGH_COMPANIONS = ("BSDF_GLOSSY", "BSDF_TRANSPARENT")


def _surface_closures(material: bpy.types.Material) -> list:
    """The shader nodes that make up the material's surface, looked for through Mix and Add Shaders.

    A Mix Shader whose unlinked factor is 0 or 1 shows only one side, so only that side counts.
    Node groups and every other node are taken as they are (a group is no BSDF we can read).
    """
    surface = _surface_node(material)
    if surface is None:
        return []
    closures, queue, seen = [], [surface], set()
    while queue:
        node = queue.pop(0)
        if node.name in seen:
            continue
        seen.add(node.name)
        if node.type in ("MIX_SHADER", "ADD_SHADER", "REROUTE"):
            sockets = [s for s in node.inputs if s.type == "SHADER" or node.type == "REROUTE"]
            factor = node.inputs[0] if node.type == "MIX_SHADER" else None
            if factor is not None and not factor.is_linked and factor.default_value in (0.0, 1.0):
                sockets = [sockets[int(factor.default_value)]]
            queue.extend(link.from_node for socket in sockets for link in socket.links)
        else:
            closures.append(node)
    return closures


def _is_refracting(node) -> bool:
    if node.type == "BSDF_PRINCIPLED":
        weight = node.inputs["Transmission Weight"]
        return not weight.is_linked and weight.default_value >= FULL_TRANSMISSION
    return node.type in ("BSDF_GLASS", "BSDF_REFRACTION")


def material_glass_kind(material: bpy.types.Material) -> str | None:
    """'Glass BSDF', 'Refraction BSDF' or 'Principled BSDF' when the material is see-through glass, else None.

    Glass means: its surface refracts everywhere. Through Mix and Add Shaders that holds when at least
    one closure refracts and every other one is a see-through companion (Glossy, Transparent); a
    partially transmissive Principled (or one whose transmission comes from a texture), a Diffuse, an
    Emission or a node group next to the glass hides part of what is behind, so the material is opaque.
    """
    closures = _surface_closures(material)
    refracting = [n for n in closures if _is_refracting(n)]
    if not refracting or any(not _is_refracting(n) and n.type not in SEE_THROUGH_COMPANIONS for n in closures):
        return None
    return REFRACTING_BSDF_NAMES[refracting[0].type]


def glass_by_material(obj: bpy.types.Object) -> str | None:
    """What makes this object glass by its materials (every one of them glass), or None."""
    materials = [slot.material for slot in obj.material_slots if slot.material is not None]
    kinds = [material_glass_kind(m) for m in materials]
    if not kinds or None in kinds:
        return None
    return kinds[0]


def resolved_role(obj: bpy.types.Object) -> tuple[str, str | None]:
    """The role SSNRB uses for this object and, for Auto resolved to refractive, the BSDF that decided it.

    A role set by the user (Opaque, Refractive, Ignored) is kept as it is; Auto is refractive when the
    object's materials are glass (see material_glass_kind), else opaque.
    """
    role = obj.ssnrb.role
    if role != "AUTO":
        return role, None
    found_by = glass_by_material(obj) if obj.type != "LIGHT" else None
    return ("REFRACTIVE", found_by) if found_by else ("OPAQUE", None)


def found_glass_line(roles: SceneRoles) -> str | None:
    """One line naming the glass that Auto found by material, or None when there is none."""
    found = [g for g in roles.glass if g.found_by]
    if not found:
        return None
    return "glass found by material: " + ", ".join(f"{g.name} ({g.found_by}, IOR {g.ior:.3g})" for g in found)


def _refracting_bsdf(material: bpy.types.Material):
    """The BSDF a glass material refracts with (Glass, Refraction, or Principled with transmission above
    0.5 or from a link), the first found upstream of its surface; None when there is none."""
    bsdfs = [n for n in _surface_bsdfs(material) if n.type in IOR_SOCKET_BSDFS]
    refracting = [n for n in bsdfs if n.type != "BSDF_PRINCIPLED"
                  or n.inputs["Transmission Weight"].default_value > 0.5
                  or n.inputs["Transmission Weight"].is_linked]
    return refracting[0] if refracting else None


def _constant(socket, default):
    """A socket's own value, or ``default`` when a link feeds it (a texture or a node cannot be read here)."""
    if socket.is_linked:
        return default
    value = socket.default_value
    return tuple(float(v) for v in value)[:3] if hasattr(value, "__len__") else float(value)


def _volume_absorption(socket, weight: float = 1.0) -> np.ndarray:
    """sigma_a (per world unit, RGB) of the volume closures feeding ``socket``, as Cycles computes them.

    Cycles' kernels (svm_node_closure_volume, svm_node_principled_volume), checked against a rendered
    slab in tests/test_glass_optics.py: Volume Absorption density * (1 - Color); Principled Volume
    density * max(1 - Color, 0) * max(1 - sqrt(Absorption Color), 0); Volume Coefficients its
    Absorption Coefficients. Add Shaders add them, a Mix Shader weighs its sides by its factor. Scattering
    (Volume Scatter, a Principled Volume's Color) is left out: it redirects light rather than absorbing it.
    A value that comes from a link, a Mix factor from a link, or a node group counts as no absorption.
    """
    total = np.zeros(3)
    for link in socket.links:
        node = link.from_node
        if node.type == "REROUTE":
            total += _volume_absorption(node.inputs[0], weight)
        elif node.type == "ADD_SHADER":
            total += _volume_absorption(node.inputs[0], weight) + _volume_absorption(node.inputs[1], weight)
        elif node.type == "MIX_SHADER":
            factor = _constant(node.inputs[0], None)
            if factor is not None:
                factor = min(max(factor, 0.0), 1.0)
                total += _volume_absorption(node.inputs[1], weight * (1.0 - factor))
                total += _volume_absorption(node.inputs[2], weight * factor)
        elif node.type == "VOLUME_ABSORPTION":
            colour, density = _constant(node.inputs["Color"], None), _constant(node.inputs["Density"], None)
            if colour is not None and density is not None:
                total += weight * max(density, 0.0) * np.maximum(1.0 - np.array(colour), 0.0)
        elif node.type == "PRINCIPLED_VOLUME":
            colour, density = _constant(node.inputs["Color"], None), _constant(node.inputs["Density"], None)
            tint = _constant(node.inputs["Absorption Color"], None)
            if colour is not None and density is not None and tint is not None:
                total += weight * max(density, 0.0) * np.maximum(1.0 - np.array(colour), 0.0) * \
                    np.maximum(1.0 - np.sqrt(np.maximum(tint, 0.0)), 0.0)
        elif node.type == "VOLUME_COEFFICIENTS":
            coefficients = _constant(node.inputs["Absorption Coefficients"], None)
            if coefficients is not None:
                total += weight * np.maximum(coefficients, 0.0)
    return total


def glass_optics(obj: bpy.types.Object) -> tuple[tuple[float, float, float], float, tuple[float, float, float]]:
    """(transmission colour, roughness, absorption sigma_a per world unit) of a glass's first material.

    What the preview's transmittance needs (DESIGN §8): the colour of one interface is the refracting
    BSDF's Color (Principled: Base Color), its roughness the BSDF's Roughness, the absorption that of
    the active output's Volume (_volume_absorption), so that light crossing d world units of glass keeps
    exp(-absorption * d). Cycles takes volume distances in world space, so the object's scale needs no
    correction. A value fed by a link reads as neutral (white, smooth, clear) instead of failing; with no
    material (an IOR override) the glass is clear.
    """
    materials = [slot.material for slot in obj.material_slots if slot.material is not None]
    if not materials or materials[0].node_tree is None:
        return (1.0, 1.0, 1.0), 0.0, (0.0, 0.0, 0.0)
    material = materials[0]
    colour, roughness = (1.0, 1.0, 1.0), 0.0
    bsdf = _refracting_bsdf(material)
    if bsdf is not None:
        colour = _constant(bsdf.inputs["Base Color" if bsdf.type == "BSDF_PRINCIPLED" else "Color"], colour)
        roughness = _constant(bsdf.inputs["Roughness"], roughness)
    output = _active_output(material)
    absorption = _volume_absorption(output.inputs["Volume"]) if output is not None else np.zeros(3)
    return tuple(colour), float(roughness), tuple(float(a) for a in absorption)


def material_ior(obj: bpy.types.Object) -> float:
    """The IOR of a refractive object: its override, else its material's refracting BSDF."""
    settings = obj.ssnrb
    if settings.use_ior_override:
        ior = float(settings.ior)
    else:
        materials = [slot.material for slot in obj.material_slots if slot.material is not None]
        if not materials:
            raise SsnrbError(f"refractive object '{obj.name}' has no material: give it a Glass, Refraction "
                             f"or Principled BSDF (transmission 1) material, or set an IOR override")
        iors = []
        for material in materials:
            refracting = _refracting_bsdf(material)
            if refracting is None:
                raise SsnrbError(f"material '{material.name}' of refractive object '{obj.name}' has no Glass, "
                                 f"Refraction or transmissive Principled BSDF: change the material or set "
                                 f"an IOR override in the object's SSNRB panel")
            socket = refracting.inputs["IOR"]
            if socket.is_linked:
                raise SsnrbError(f"the IOR of material '{material.name}' ({obj.name}) comes from a node link; "
                                 f"set an IOR override in the object's SSNRB panel")
            iors.append(float(socket.default_value))
        ior = iors[0]
    if not math.isfinite(ior) or ior <= 1.0:
        raise SsnrbError(f"refractive object '{obj.name}' has IOR {ior}: it must be above 1 (glass is about 1.5)")
    return ior


def _check_images(obj: bpy.types.Object) -> None:
    """An image texture whose file is gone renders magenta: refuse it before rendering."""
    for slot in obj.material_slots:
        material = slot.material
        if material is None or material.node_tree is None:
            continue
        for node in material.node_tree.nodes:
            image = getattr(node, "image", None)
            if node.type != "TEX_IMAGE" or image is None or image.packed_file is not None or image.source != "FILE":
                continue
            path = bpy.path.abspath(image.filepath, library=image.library)
            if not path or not os.path.isfile(path):
                raise SsnrbError(f"image '{image.name}' used by material '{material.name}' (object '{obj.name}') "
                                 f"is missing: {path or '(no file path)'}; relink it (File > External Data > "
                                 f"Find Missing Files) or pack it")


# Blender stores an inf typed into a location or scale as FLT_MAX (3.4e38), a finite float: no
# scene is that large, so such magnitudes count as infinite too.
LARGEST_TRANSFORM_VALUE = 1e30


def _check_transform(obj: bpy.types.Object) -> None:
    values = np.array(obj.matrix_world, dtype=np.float64)
    if not np.all(np.isfinite(values)) or np.abs(values).max() > LARGEST_TRANSFORM_VALUE:
        raise SsnrbError(f"object '{obj.name}' has a non-finite transform (NaN or inf); reset its location, "
                         f"rotation and scale")


def _vec(v) -> list[float]:
    return [float(x) for x in v]


def gather_variation(scene: bpy.types.Scene, roles_camera, movable_objects, variable_lights) -> dict:
    settings = scene.ssnrb
    camera = {"mode": settings.camera_mode}
    if settings.camera_mode == "ORBIT":
        if settings.radius_min > settings.radius_max:
            raise SsnrbError("camera orbit: Radius Min is above Radius Max")
        camera.update(target=_vec(settings.camera_target),
                      radius=[settings.radius_min, settings.radius_max],
                      azimuth=[settings.azimuth_min, settings.azimuth_max],
                      elevation=[settings.elevation_min, settings.elevation_max])
    elif settings.camera_mode == "PATH":
        if roles_camera.animation_data is None or roles_camera.animation_data.action is None:
            raise SsnrbError(f"camera '{roles_camera.name}' has no animation: animate it, or choose the Orbit "
                             f"or Fixed camera mode")
        camera["frame_range"] = [scene.frame_start, scene.frame_end]
    movables = {}
    for obj in movable_objects:
        s = obj.ssnrb
        base_loc, base_rot = np.array(obj.location), np.array(obj.rotation_euler)
        movables[obj.name] = {
            "location_min": _vec(base_loc + np.minimum(s.location_min, s.location_max)),
            "location_max": _vec(base_loc + np.maximum(s.location_min, s.location_max)),
            "rotation_min": _vec(base_rot + np.minimum(s.rotation_min, s.rotation_max)),
            "rotation_max": _vec(base_rot + np.maximum(s.rotation_min, s.rotation_max)),
        }
    lights = {}
    for obj in variable_lights:
        s = obj.ssnrb
        base_loc = np.array(obj.location)
        lights[obj.name] = {
            "energy": sorted([float(s.energy_min), float(s.energy_max)]),
            "color_min": _vec(np.minimum(s.color_min, s.color_max)),
            "color_max": _vec(np.maximum(s.color_min, s.color_max)),
            "location_min": _vec(base_loc + (np.minimum(s.location_min, s.location_max) if s.movable else 0)),
            "location_max": _vec(base_loc + (np.maximum(s.location_min, s.location_max) if s.movable else 0)),
        }
    return {"camera": camera, "movables": movables, "lights": lights}


def gather_roles(scene: bpy.types.Scene) -> SceneRoles:
    camera = scene.camera
    if camera is None:
        if scene.ssnrb.camera_mode != "ORBIT":
            raise SsnrbError(f"scene '{scene.name}' has no camera: add one (Add > Camera) and make it the "
                             f"scene camera, or set the SSNRB camera mode to Orbit with a camera object")
        raise SsnrbError(f"scene '{scene.name}' has no scene camera to move along the orbit: add a camera")
    if camera.type != "CAMERA":
        raise SsnrbError(f"scene camera '{camera.name}' is not a camera object")
    glass, opaque, lights, ignored, movable, variable_lights, auto = [], [], [], [], [], [], []
    for obj in sorted(scene.objects, key=lambda o: o.name):
        if obj.hide_render:
            continue
        role, found_by = resolved_role(obj)
        if obj.ssnrb.role == "AUTO" and obj.type != "LIGHT":
            auto.append(obj.name)
        if obj.type == "LIGHT":
            lights.append(obj.name)
            if obj.ssnrb.variable_light:
                variable_lights.append(obj)
            continue
        if role == "IGNORED":
            ignored.append(obj.name)
            continue
        if role == "REFRACTIVE":
            # Glass that Auto found says so, and that setting a role is the other way out.
            subject = (f"refractive object '{obj.name}'" if found_by is None else
                       f"object '{obj.name}' (glass by its {found_by} material, role Auto)")
            or_role = "" if found_by is None else ", or set its SSNRB role to Opaque or Ignored"
            if obj.type != "MESH":
                raise SsnrbError(f"{subject} is a {obj.type.lower()}, not a mesh: convert it "
                                 f"(Object > Convert > Mesh) or set its SSNRB role to Opaque")
            if len(obj.data.polygons) == 0:
                raise SsnrbError(f"{subject} has no faces: glass needs a closed surface{or_role}")
            problem = closed_surface_problem(obj)
            if problem:
                raise SsnrbError(f"{subject} is not a closed surface: {problem}, even with its coincident "
                                 f"vertices merged; refraction needs a watertight mesh (Mesh > Clean Up > Merge by "
                                 f"Distance with a larger distance, then Fill Holes, or Solidify){or_role}")
            _check_transform(obj)
            ior = material_ior(obj)
            colour, roughness, absorption = glass_optics(obj)
            glass.append(GlassObject(slot=len(glass), name=obj.name, ior=ior, found_by=found_by,
                                     colour=colour, roughness=roughness, absorption=absorption))
        elif obj.type in ("MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES", "POINTCLOUD", "VOLUME"):
            _check_transform(obj)
            _check_images(obj)
            opaque.append(obj.name)
        else:
            continue
        if obj.ssnrb.movable:
            movable.append(obj)
    if not glass:
        raise SsnrbError(f"scene '{scene.name}' has no refractive object: select the glass and set its role to "
                         f"Refractive (Object Properties > SSNRB, or obj.ssnrb.role = 'REFRACTIVE'); no object "
                         f"with role Auto has a Glass, Refraction or fully transmissive Principled BSDF material")
    _check_transform(camera)
    variation = gather_variation(scene, camera, movable, variable_lights)
    return SceneRoles(camera=camera, glass=glass, opaque=opaque, lights=lights, ignored=ignored,
                      variation=variation, auto=auto)


def resolved_role_record(roles: SceneRoles) -> dict:
    """For the manifest: each object's role as used, and whether Auto chose it (and by which BSDF)."""
    record = {}
    for g in roles.glass:
        record[g.name] = {"role": "refractive", "auto": g.name in roles.auto, "found_by": g.found_by}
    for role, names in (("opaque", roles.opaque), ("ignored", roles.ignored)):
        for name in names:
            record[name] = {"role": role, "auto": name in roles.auto, "found_by": None}
    return dict(sorted(record.items()))


def scene_bounds(scene: bpy.types.Scene, roles: SceneRoles, margin: float = 0.02) -> dict:
    """World AABB of everything that can be seen, over the whole variation range."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for name in roles.opaque + [g.name for g in roles.glass]:
        obj = scene.objects[name]
        corners = np.array([obj.matrix_world @ Vector(c) for c in obj.bound_box])
        obj_lo, obj_hi = corners.min(0), corners.max(0)
        ranges = roles.variation["movables"].get(name)
        if ranges is not None:
            # Any rotation stays inside the sphere around the origin through the farthest corner.
            reach = np.linalg.norm(corners - np.array(obj.matrix_world.translation), axis=1).max()
            obj_lo = np.minimum(obj_lo, np.array(ranges["location_min"]) - reach)
            obj_hi = np.maximum(obj_hi, np.array(ranges["location_max"]) + reach)
        lo, hi = np.minimum(lo, obj_lo), np.maximum(hi, obj_hi)
    extent = np.maximum(hi - lo, 1e-3)
    lo, hi = lo - margin * extent, hi + margin * extent
    return {"min": lo.tolist(), "max": hi.tolist()}


def content_hash(scene: bpy.types.Scene, roles: SceneRoles) -> str:
    """A hash of what the renders depend on: geometry, transforms, materials, roles, ranges.

    Roles enter as resolved (glass and opaque lists), so glass found by Auto hashes like the same
    object marked Refractive (the renders are the same), and a material edit that changes what Auto
    finds changes the hash.
    """
    digest = hashlib.sha256()

    digest.update(json.dumps({"glass": [(g.name, g.ior) for g in roles.glass], "opaque": roles.opaque,
                              "lights": roles.lights, "variation": roles.variation}, sort_keys=True).encode())
    for name in roles.opaque + [g.name for g in roles.glass] + roles.lights + [roles.camera.name]:
        obj = scene.objects[name]
        digest.update(name.encode())
        digest.update(np.array(obj.matrix_world, dtype=np.float64).tobytes())
        if obj.type == "MESH":
            coords = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
            obj.data.vertices.foreach_get("co", coords)
            digest.update(coords.tobytes())
            digest.update(str(len(obj.data.polygons)).encode())
        digest.update(",".join(s.material.name if s.material else "-" for s in obj.material_slots).encode())
        if obj.type == "LIGHT":
            digest.update(f"{obj.data.type}{obj.data.energy}{tuple(obj.data.color)}".encode())
    return digest.hexdigest()[:16]
