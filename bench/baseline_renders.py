"""The renders the baseline benches share: a beauty image with Cycles or EEVEE through the exporter's
FrameRenderer, and an EEVEE settings variant on top of render.eevee_refraction_at_best.

render_baselines.py (Cycles 1..256 spp and EEVEE against the 1024-spp reference) and eevee_sweep.py
(EEVEE's settings swept) both render through these, so neither imports the other.
"""

from __future__ import annotations

import time

import numpy as np


def beauty_image(renderer, scene, spp: int, engine: str) -> tuple[np.ndarray, float]:
    """The beauty of the renderer's current frame at ``spp`` with ``engine``: (H, W, 3) linear RGB, seconds."""
    renderer._apply(renderer.beauty_settings)
    scene.cycles.samples = spp
    scene.render.engine = engine
    start = time.perf_counter()
    raw = renderer._render(["beauty"], renderer.job.resolution, f"{engine}{spp}")
    seconds = time.perf_counter() - start
    return np.stack([raw[f"beauty.Combined.{c}"] for c in "RGB"], axis=-1), seconds


def apply_eevee_variant(scratch, scene, roles, settings: dict) -> dict:
    """One variant on top of eevee_refraction_at_best; -> the settings as set, for the record."""
    import bpy

    from ..ssnrb_addon.render import eevee_refraction_at_best

    record = eevee_refraction_at_best(scratch, scene)
    scratch.set(scene.eevee, "taa_render_samples", settings["taa"])
    options = scene.eevee.ray_tracing_options
    scratch.set(options, "screen_trace_quality", settings["trace_quality"])
    scratch.set(options, "use_denoise", settings["denoise"])
    for glass in roles.glass:
        obj = scene.objects[glass.name]
        size = float(max(obj.dimensions))
        for slot in obj.material_slots:
            material = slot.material
            if material is None or not material.name.startswith("ssnrb_glass_"):
                continue
            scratch.set(material, "thickness_mode", settings["thickness_mode"])
            scratch.set(material, "use_thickness_from_shadow", settings["thickness"] == "shadow")
            if settings["thickness"] == "object":
                tree = material.node_tree
                outputs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"]
                output = next((n for n in outputs if n.is_active_output), outputs[0])
                value = tree.nodes.new("ShaderNodeValue")
                value.outputs[0].default_value = size
                link = tree.links.new(value.outputs[0], output.inputs["Thickness"])
                scratch.on_exit(lambda tree=tree, node=value, link=link: (tree.links.remove(link),
                                                                          tree.nodes.remove(node)))
                record["object_size"] = size
    bpy.context.view_layer.update()
    return {**record, **settings}
