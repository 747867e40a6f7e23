"""Render modes: one set of instrumented materials serves every SSNRB render.

Each material is copied and wrapped so that what it shows depends on the view layer's
``ssnrb_mode`` (read with a View Layer attribute node). A Cycles call then renders several
modes as view layers of a single multilayer EXR (render.py groups them). Data passes
(Position, Normal, Depth) skip Transparent BSDF surfaces, which is how a layer hides what
it must not see. Every view layer costs Cycles a fresh sync of meshes and shaders and a BVH
build, so the number of layers, not their pixels, sets most of an export frame's time.
"""

from __future__ import annotations

import bpy

from ..errors import SsnrbError
from .scratch import Scratch

MODE_BEAUTY = 0
MODE_OPAQUE = 1          # opaque surfaces as they are, glass removed; albedo/roughness/uv/index AOVs
MODE_GLASS_FRONT = 2     # only glass slot s, as an opaque diffuse surface
MODE_GLASS_BACK = 3      # only glass slot s, front faces see-through (they write the FRONT AOVs), back faces opaque
MODE_TARGET_POSITION = 4  # glass refracts; opaque surfaces emit (position + offset)
MODE_TARGET_UVINDEX = 5   # glass refracts; opaque surfaces emit (u, v, object index)
MODE_TARGET_ALBEDO = 6    # glass refracts; opaque surfaces emit their albedo
MODE_SCREEN = 7           # glass removed; opaque surfaces emit their albedo (no light paths to trace)

MODE_PROPERTY = "ssnrb_mode"
SLOT_PROPERTY = "ssnrb_slot"
IOR_PROPERTY = "ssnrb_ior"
INDEX_PROPERTY = "ssnrb_index"

AOV_ALBEDO = "ssnrb_albedo"
AOV_ROUGHNESS = "ssnrb_roughness"
AOV_UV = "ssnrb_uv"
AOV_INDEX = "ssnrb_index"
# Written by the front faces of the layer's own glass slot as the ray passes through them, so that a
# MODE_GLASS_BACK layer in Cycles holds both sides of a glass object (AOVs add up along transparent
# bounces; a closed surface seen from outside is entered exactly once before the first back face).
AOV_FRONT_POSITION = "ssnrb_front_position"
AOV_FRONT_NORMAL = "ssnrb_front_normal"
AOV_FRONT_COVERAGE = "ssnrb_front_coverage"


class _Builder:
    """Small node-graph helpers over one material or world tree."""

    def __init__(self, tree):
        self.tree, self.nodes, self.links = tree, tree.nodes, tree.links

    def node(self, kind, **props):
        node = self.nodes.new(kind)
        for key, value in props.items():
            setattr(node, key, value)
        return node

    def feed(self, source, socket):
        """Link a socket into `socket`, or set its default value from a constant."""
        if isinstance(source, bpy.types.NodeSocket):
            self.links.new(source, socket)
        else:
            value = list(source) if hasattr(source, "__len__") else source
            if hasattr(socket.default_value, "__len__") and not hasattr(value, "__len__"):
                value = [value] * len(socket.default_value)
            if hasattr(socket.default_value, "__len__") and len(value) != len(socket.default_value):
                value = (list(value) + [1.0] * 4)[: len(socket.default_value)]
            socket.default_value = value

    def attribute(self, kind, name):
        return self.node("ShaderNodeAttribute", attribute_type=kind, attribute_name=name).outputs["Fac"]

    def math(self, operation, a, b, c=None):
        node = self.node("ShaderNodeMath", operation=operation)
        self.feed(a, node.inputs[0])
        self.feed(b, node.inputs[1])
        if c is not None:
            self.feed(c, node.inputs[2])
        return node.outputs[0]

    def equals(self, a, b):
        return self.math("COMPARE", a, b, 0.25)

    def mix(self, factor, first, second):
        node = self.node("ShaderNodeMixShader")
        self.feed(factor, node.inputs["Fac"])
        if first is not None:
            self.links.new(first, node.inputs[1])
        if second is not None:
            self.links.new(second, node.inputs[2])
        return node.outputs[0]

    def emission(self, colour):
        node = self.node("ShaderNodeEmission")
        self.feed(colour, node.inputs["Color"])
        node.inputs["Strength"].default_value = 1.0
        return node.outputs[0]

    def shader(self, kind, **inputs):
        node = self.node(kind)
        for name, value in inputs.items():
            self.feed(value, node.inputs[name])
        return node.outputs[0]

    def aov(self, name, source, socket_name):
        node = self.node("ShaderNodeOutputAOV", aov_name=name)
        self.feed(source, node.inputs[socket_name])


def _active_output(tree):
    outputs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"]
    active = [n for n in outputs if n.is_active_output]
    return (active or outputs or [None])[0]


def _upstream_bsdf(socket):
    """The first diffuse-like BSDF feeding a shader socket (breadth first)."""
    queue = [link.from_node for link in socket.links]
    seen = set()
    while queue:
        node = queue.pop(0)
        if node.name in seen:
            continue
        seen.add(node.name)
        if node.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"):
            return node
        for s in node.inputs:
            if s.type == "SHADER":
                queue.extend(link.from_node for link in s.links)
    return None


def _source(socket):
    return socket.links[0].from_socket if socket.is_linked else tuple(socket.default_value) \
        if hasattr(socket.default_value, "__len__") else socket.default_value


def instrument_opaque_material(material, position_offset):
    builder = _Builder(material.node_tree)
    output = _active_output(material.node_tree) or builder.node("ShaderNodeOutputMaterial")
    surface = output.inputs["Surface"]
    original = surface.links[0].from_socket if surface.is_linked else None
    bsdf = _upstream_bsdf(surface) if original is not None else None
    if bsdf is not None:
        albedo = _source(bsdf.inputs["Base Color" if bsdf.type == "BSDF_PRINCIPLED" else "Color"])
        roughness = _source(bsdf.inputs["Roughness"])
    else:
        albedo, roughness = tuple(material.diffuse_color), material.roughness
    mode = builder.attribute("VIEW_LAYER", MODE_PROPERTY)
    index = builder.attribute("OBJECT", INDEX_PROPERTY)
    geometry = builder.node("ShaderNodeNewGeometry")
    shifted = builder.node("ShaderNodeVectorMath", operation="ADD")
    builder.links.new(geometry.outputs["Position"], shifted.inputs[0])
    shifted.inputs[1].default_value = position_offset
    uv = builder.node("ShaderNodeUVMap")
    split_uv = builder.node("ShaderNodeSeparateXYZ")
    builder.links.new(uv.outputs["UV"], split_uv.inputs[0])
    uv_index = builder.node("ShaderNodeCombineXYZ")
    builder.links.new(split_uv.outputs["X"], uv_index.inputs["X"])
    builder.links.new(split_uv.outputs["Y"], uv_index.inputs["Y"])
    builder.feed(index, uv_index.inputs["Z"])

    result = original
    if result is None:  # an output with nothing linked renders black; keep that for beauty
        result = builder.shader("ShaderNodeEmission", Strength=0.0)
    transparent = builder.shader("ShaderNodeBsdfTransparent")
    for mode_value, shader in (
        (MODE_GLASS_FRONT, transparent),
        (MODE_GLASS_BACK, transparent),
        (MODE_TARGET_POSITION, builder.emission(shifted.outputs[0])),
        (MODE_TARGET_UVINDEX, builder.emission(uv_index.outputs[0])),
        (MODE_TARGET_ALBEDO, builder.emission(albedo)),
        (MODE_SCREEN, builder.emission(albedo)),
    ):
        result = builder.mix(builder.equals(mode, mode_value), result, shader)
    builder.links.new(result, surface)
    builder.aov(AOV_ALBEDO, albedo, "Color")
    builder.aov(AOV_ROUGHNESS, roughness, "Value")
    builder.aov(AOV_UV, uv.outputs["UV"], "Color")
    builder.aov(AOV_INDEX, index, "Value")
    # Emitters would otherwise all become lights to sample in the target renders.
    material.cycles.emission_sampling = "NONE"


def _total_internal_reflection(builder, geometry, ior):
    """1 where Snell's law has no refracted ray at this shading point: k = 1 - eta^2 (1 - cos^2) < 0, with
    cos = Incoming . Normal (Cycles faces the shading normal towards the incoming ray) and eta = 1/IOR entering
    the glass, IOR leaving it (back faces), as tests/reference_tracer.py computes it."""
    cosine = builder.node("ShaderNodeVectorMath", operation="DOT_PRODUCT")
    builder.links.new(geometry.outputs["Incoming"], cosine.inputs[0])
    builder.links.new(geometry.outputs["Normal"], cosine.inputs[1])
    entering = builder.math("DIVIDE", 1.0, ior)
    eta = builder.math("MULTIPLY_ADD", geometry.outputs["Backfacing"], builder.math("SUBTRACT", ior, entering),
                       entering)
    sine_squared = builder.math("SUBTRACT", 1.0, builder.math("MULTIPLY", cosine.outputs["Value"],
                                                                cosine.outputs["Value"]))
    k = builder.math("SUBTRACT", 1.0, builder.math("MULTIPLY", builder.math("MULTIPLY", eta, eta), sine_squared))
    return builder.math("LESS_THAN", k, 0.0)


def instrument_glass_material(material):
    """The glass as the artist made it in the beauty; in every other mode what that layer needs of it.

    The material's Volume (a Volume Absorption tint, say) stays in the beauty only: data and target layers
    see the bare surface, or a target's emitted value would come back tinted. Displacement is dropped in
    every mode, so that all layers see the same surface.
    """
    builder = _Builder(material.node_tree)
    output = _active_output(material.node_tree) or builder.node("ShaderNodeOutputMaterial")
    surface = output.inputs["Surface"]
    original = surface.links[0].from_socket if surface.is_linked else None
    volume = output.inputs["Volume"]
    original_volume = volume.links[0].from_socket if volume.is_linked else None
    for link in list(output.inputs["Displacement"].links):
        builder.links.remove(link)
    mode = builder.attribute("VIEW_LAYER", MODE_PROPERTY)
    if original_volume is not None:  # Cycles reads the View Layer attribute in the volume too (BLENDER_5_NOTES §14)
        builder.links.new(builder.mix(builder.equals(mode, MODE_BEAUTY), None, original_volume), volume)
    mine = builder.equals(builder.attribute("OBJECT", SLOT_PROPERTY), builder.attribute("VIEW_LAYER", SLOT_PROPERTY))
    transparent = builder.shader("ShaderNodeBsdfTransparent")
    diffuse = builder.shader("ShaderNodeBsdfDiffuse", Color=(1, 1, 1, 1))
    geometry = builder.node("ShaderNodeNewGeometry")
    backfacing = geometry.outputs["Backfacing"]
    front = builder.mix(mine, transparent, diffuse)
    mine_front = builder.math("MULTIPLY", mine, builder.math("SUBTRACT", 1.0, backfacing))
    for aov_name, value in ((AOV_FRONT_POSITION, geometry.outputs["Position"]),
                            (AOV_FRONT_NORMAL, geometry.outputs["Normal"])):
        gated = builder.node("ShaderNodeVectorMath", operation="SCALE")
        builder.links.new(value, gated.inputs[0])
        builder.feed(mine_front, gated.inputs["Scale"])
        builder.aov(aov_name, gated.outputs[0], "Color")
    builder.aov(AOV_FRONT_COVERAGE, mine_front, "Value")
    back = builder.mix(mine, transparent, builder.mix(backfacing, transparent, diffuse))
    ior = builder.attribute("OBJECT", IOR_PROPERTY)
    refraction = builder.node("ShaderNodeBsdfRefraction")
    refraction.inputs["Roughness"].default_value = 0.0
    refraction.inputs["Color"].default_value = (1, 1, 1, 1)
    builder.feed(ior, refraction.inputs["IOR"])
    # the targets meet a total internal reflection (Snell's k < 0 for this side's eta) with a mirror: with glossy
    # bounces allowed (the export's tir_reflections) a gem's path goes on to where it leaves the stone, without
    # them it ends there as it did with Refraction alone
    mirror = builder.shader("ShaderNodeBsdfGlossy", Roughness=0.0, Color=(1, 1, 1, 1))
    target_glass = builder.mix(_total_internal_reflection(builder, geometry, ior), refraction.outputs[0], mirror)

    result = original if original is not None else builder.shader("ShaderNodeEmission", Strength=0.0)
    result = builder.mix(builder.math("GREATER_THAN", mode, MODE_GLASS_BACK + 0.5), result, target_glass)
    for mode_value, shader in ((MODE_OPAQUE, transparent), (MODE_GLASS_FRONT, front), (MODE_GLASS_BACK, back),
                               (MODE_SCREEN, transparent)):
        result = builder.mix(builder.equals(mode, mode_value), result, shader)
    builder.links.new(result, surface)


def instrument_world(scratch: Scratch, scene) -> None:
    """The world lights beauty and the opaque layer only; data layers see black."""
    if scene.world is None or scene.world.node_tree is None:
        return
    world = scene.world.copy()
    scratch.on_exit(lambda: bpy.data.worlds.remove(world))
    scratch.set(scene, "world", world)
    builder = _Builder(world.node_tree)
    outputs = [n for n in world.node_tree.nodes if n.type == "OUTPUT_WORLD"]
    if not outputs or not outputs[0].inputs["Surface"].is_linked:
        return
    surface = outputs[0].inputs["Surface"]
    original = surface.links[0].from_socket
    mode = builder.attribute("VIEW_LAYER", MODE_PROPERTY)
    builder.links.new(builder.mix(builder.math("GREATER_THAN", mode, MODE_OPAQUE + 0.5), original, None), surface)


def instrument_objects(scratch: Scratch, scene, roles, position_offset) -> None:
    """Give every rendered object instrumented copies of its materials and its SSNRB ids."""
    copies: dict[tuple[str, str], bpy.types.Material] = {}

    def instrumented(material, role):
        key = (material.name if material else "", role)
        if key not in copies:
            if material is None:
                copy = bpy.data.materials.new("ssnrb_default")
                copy.diffuse_color = (0.8, 0.8, 0.8, 1.0)
            else:
                copy = material.copy()
            copy.name = f"ssnrb_{role}_{key[0]}"
            copies[key] = copy
            scratch.on_exit(lambda c=copy: bpy.data.materials.remove(c))
            if role == "glass":
                instrument_glass_material(copy)
            else:
                instrument_opaque_material(copy, position_offset)
        return copies[key]

    def assign(obj, role):
        if not obj.material_slots:
            if obj.type != "MESH" or role == "glass":
                if role == "glass":
                    raise SsnrbError(f"refractive object '{obj.name}' has no material slot")
                return
            obj.data.materials.append(instrumented(None, role))
            scratch.on_exit(lambda data=obj.data: data.materials.pop())
            return
        for slot in obj.material_slots:
            scratch.set(slot, "material", instrumented(slot.material, role))

    for glass in roles.glass:
        obj = scene.objects[glass.name]
        scratch.set_item(obj, SLOT_PROPERTY, float(glass.slot))
        scratch.set_item(obj, IOR_PROPERTY, float(glass.ior))
        assign(obj, "glass")
    for name in roles.opaque:
        obj = scene.objects[name]
        scratch.set_item(obj, INDEX_PROPERTY, float(roles.opaque_index(name)))
        assign(obj, "opaque")
    for name in roles.ignored:
        scratch.set(scene.objects[name], "hide_render", True)
