"""The preview feeds EEVEE buffers to networks trained on Cycles: the inputs must agree."""

import numpy as np
import pytest
from blender_scenes import write_scene

from ssnrb.ssnrb_addon import render_modes, roles
from ssnrb.ssnrb_addon.render import FrameRenderer, RenderJob
from ssnrb.ssnrb_addon.scratch import Scratch

# Network inputs and their bound (median and 99th percentile of |EEVEE - Cycles| on covered pixels).
INPUT_BOUNDS = {
    "opaque.position": (2e-3, 1e-2), "opaque.normal": (1e-3, 1e-2), "opaque.albedo": (2e-3, 2e-2),
    "opaque.roughness": (1e-3, 1e-2), "opaque.coverage": (0.0, 0.0),
    "glass0.front.position": (2e-3, 1e-2), "glass0.front.normal": (2e-3, 2e-2),
    "glass0.back.position": (2e-3, 1e-2), "glass0.back.normal": (3e-3, 3e-2), "glass0.coverage": (0.0, 0.0),
}


@pytest.fixture(scope="module")
def both_engines(tmp_path_factory):
    import bpy

    write_scene(tmp_path_factory.mktemp("agree") / "scene.blend", glass=("sphere",), texture="smooth")
    scene = bpy.context.scene
    found = roles.gather_roles(scene)
    out = {}
    for engine in ("CYCLES", "BLENDER_EEVEE"):
        with Scratch() as scratch:
            render_modes.instrument_objects(scratch, scene, found, [10.0, 10.0, 10.0])
            render_modes.instrument_world(scratch, scene)
            # Cycles renders its glass layers here (the independent reference), the preview traces its own
            glass_surfaces = "rendered" if engine == "CYCLES" else "traced"
            renderer = FrameRenderer(scratch, scene, found, RenderJob(48, 4, 1, False, False, engine=engine,
                                                                      glass_surfaces=glass_surfaces),
                                     [10.0, 10.0, 10.0])
            if engine == "CYCLES":
                out[engine] = renderer.decode(renderer._render(renderer.data_layers, 48, engine))
            else:  # the preview's own calls (glass layers without shadows, the opaque layer lit)
                out[engine], _ = renderer.render_preview(compare=False, samples=1)
    return out


def test_eevee_inputs_agree_with_cycles(both_engines):
    cycles, eevee = both_engines["CYCLES"], both_engines["BLENDER_EEVEE"]
    report = []
    for group, (median_bound, p99_bound) in INPUT_BOUNDS.items():
        names = [n for n in cycles if n == group or n.startswith(group + ".")]
        coverage = cycles["glass0.coverage" if group.startswith("glass0") else "opaque.coverage"] > 0.5
        if group.startswith("glass0.back"):
            coverage &= eevee["glass0.coverage"] > 0.5
        difference = np.concatenate([np.abs(eevee[n] - cycles[n])[coverage] for n in names])
        median, p99 = float(np.median(difference)), float(np.percentile(difference, 99))
        report.append(f"{group}: median {median:.1e}, p99 {p99:.1e}")
        assert median <= median_bound and p99 <= p99_bound, report[-1]
    direct = np.abs(eevee["direct.r"] - cycles["direct.r"])[cycles["opaque.coverage"] > 0.5]
    report.append(f"direct light (not an input): median {np.median(direct):.1e}")
    print("\n".join(report))


def test_a_uniform_world_lights_the_same_through_the_smallest_probe(tmp_path):
    """The preview lights a one-colour world through EEVEE's smallest world probe (~0.8 s less a call on
    software GL); the lit image must not change, and a textured world is not taken for a uniform one."""
    import bpy

    from ssnrb.ssnrb_addon.render import SMALLEST_WORLD_PROBE, world_is_uniform

    write_scene(tmp_path / "scene.blend", glass=("sphere",), texture="checker")
    scene = bpy.context.scene
    assert world_is_uniform(scene.world) and world_is_uniform(None)
    found = roles.gather_roles(scene)
    lit = {}
    with Scratch() as scratch:
        render_modes.instrument_objects(scratch, scene, found, [10.0, 10.0, 10.0])
        render_modes.instrument_world(scratch, scene)
        renderer = FrameRenderer(scratch, scene, found, RenderJob(32, 1, 1, False, False, engine="BLENDER_EEVEE"),
                                 [10.0, 10.0, 10.0])
        for probe in ("1024", SMALLEST_WORLD_PROBE):
            scene.world.probe_resolution = probe
            raw = renderer._render(["opaque"], 32, f"probe{probe}")
            lit[probe] = np.stack([raw[f"opaque.Combined.{c}"] for c in "RGB"], axis=-1)
    difference = float(np.abs(lit["1024"] - lit[SMALLEST_WORLD_PROBE]).max())
    print(f"lit image, world probe 1024 vs {SMALLEST_WORLD_PROBE}: max |difference| {difference:.1e}")
    assert lit["1024"].mean() > 0.01 and difference < 1 / 255  # measured 9.8e-4: under one 8-bit level

    tree = scene.world.node_tree
    sky = tree.nodes.new("ShaderNodeTexSky")
    tree.links.new(sky.outputs["Color"], tree.nodes["Background"].inputs["Color"])
    assert not world_is_uniform(scene.world)
