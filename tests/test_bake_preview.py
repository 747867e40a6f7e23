"""Through the installed extension: roles set by properties, Bake, then the EEVEE preview against Cycles.

The scene has a textured sky and a sphere tinted by Volume Absorption, rendered 32 x 24. The preview is
scored against Cycles in absolute terms (inside the glass and over the whole frame, next to EEVEE at its
best), and on the scene's glass mask between composites of EEVEE's lit glass-free image with the same
glass shading: identity (the point straight behind the glass) and oracle (the target traced by
tests/reference_tracer.py through the scene meshes).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).parent / "scripts" / "installed_bake_preview.py"
PREVIEW_OVER_EEVEE = 0.8  # measured 0.38 (32 x 24, B after 300 steps); the bare lookup 1.23, no tint 0.88
TINT_RATIO_TOLERANCE = 1.5  # preview G/R 3.57 against Cycles' 2.84 (1.26x); untinted 1.24, 2.3x off


@pytest.fixture(scope="module")
def outcome(tmp_path_factory):
    work = tmp_path_factory.mktemp("installed")
    env = dict(os.environ, BLENDER_USER_EXTENSIONS=str(work / "ext"), BLENDER_USER_CONFIG=str(work / "config"))
    proc = subprocess.run([sys.executable, str(SCRIPT), str(work)], capture_output=True, text=True, errors="replace",
                          env=env, timeout=1200)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT"):
            result = json.loads(line[len("RESULT"):])
            print(json.dumps(result, indent=1))
            return result
    raise AssertionError(f"no result (exit {proc.returncode})\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")


def test_bake_writes_dataset_and_checkpoint_and_leaves_the_blend(outcome):
    assert outcome["bake"] == ["FINISHED"]
    assert outcome["blend_unchanged"]
    assert outcome["dataset_frames"] == 40
    assert outcome["checkpoints"], "the bake must leave a checkpoint"
    # the gate's report in the panel, one line per candidate, and the shipped one's error as an image
    shipped = outcome["shipped"]
    lines = outcome["bake_report"].splitlines()
    assert lines[0] == f"Shipped: {shipped['shipped']} (lowest val albedo L1)"
    assert [line.lstrip("* ").split()[0] for line in lines[1:4]] == ["straight", "prior", "trained"]
    best = min(c["albedo_l1"] for c in shipped["candidates"])
    chosen = next(c for c in shipped["candidates"] if c["name"] == shipped["shipped"])
    assert chosen["albedo_l1"] <= best * 1.005
    assert outcome["bake_error_size"] == [32, 32], "image SSNRB Bake Error: a val frame at the dataset's size"


def _gap_closed(outcome, composite, where="in_glass", shaded=False):
    """Share of the identity-to-oracle L1 gap (against Cycles) that a composite closes; ``shaded``: the references
    with the preview's glass shading, else the bare lookups."""
    kind = "_shaded" if shaded else ""
    identity, oracle = outcome[f"identity{kind}_vs_cycles_{where}"], outcome[f"oracle{kind}_vs_cycles_{where}"]
    return (identity - outcome[f"{composite}_vs_cycles_{where}"]) / (identity - oracle)


def test_the_identity_and_oracle_composites_frame_a_real_gap(outcome):
    """The references the preview is scored between, both with the preview's glass shading: ignoring refraction
    is clearly worse than the traced lookup on the pixels the tracer reaches (an oracle fed the identity's points
    scores 1.0; measured 0.94, and 0.86 while the lit image lacked EEVEE's ray tracing and held one sample, which
    darkened the identity more than the oracle). Neither composite depends on the network, so the ratio is the
    scene's."""
    reached = outcome["traced_valid_pixels"] + outcome["traced_escaped_pixels"]
    assert outcome["glass_pixels"] > 60 and reached > 0.7 * outcome["glass_pixels"]
    assert outcome["oracle_shaded_vs_cycles_traced"] < 0.96 * outcome["identity_shaded_vs_cycles_traced"]


def test_preview_closes_half_the_identity_to_oracle_gap_and_changes_only_the_glass(outcome):
    """Scored against Cycles where the traced path reaches an opaque surface, between the shaded identity and
    the shaded traced-oracle composites. The bound lies between the preview (measured 0.78; 0.96 with the lit
    image of one sample and no ray tracing, where the gap was wider) and the broken variant of it whose points sit
    one pixel to the right on screen (-0.49; 0.18)."""
    closed = _gap_closed(outcome, "preview", "traced", shaded=True)
    off = _gap_closed(outcome, "one_pixel_off", "traced", shaded=True)
    print(f"preview closes {closed:.2f} of the shaded identity-to-oracle gap on the traced pixels, one pixel off "
          f"{off:.2f}")
    assert closed >= 0.5 > off
    assert outcome["preview_vs_cycles_traced"] < outcome["one_pixel_off_vs_cycles_traced"]
    assert outcome["preview_valid_of_traced_valid"] >= 0.9
    assert outcome["preview_vs_eevee_in_mask"] > 0.02, "the preview must change the glass pixels"
    assert outcome["preview_vs_eevee_outside_max"] == 0.0


def test_the_comparison_shows_eevee_with_its_own_refraction_on(outcome):
    """EEVEE at its best, not the dark blob it draws with refraction off (the scene as it is, F12 in the EEVEE
    view): closer to Cycles inside the glass."""
    with_refraction = outcome["eevee_vs_cycles_in_glass"]
    without = outcome["eevee_without_refraction_vs_cycles_in_glass"]
    print(f"EEVEE vs Cycles in the glass: refraction on {with_refraction:.4f}, off {without:.4f}")
    assert with_refraction < 0.8 * without


def test_preview_size_is_the_scenes_and_a_second_preview_is_warm(outcome):
    """The scene's render size and aspect (32 x 24), not the dataset's square; the warm seconds are printed, not
    asserted (speed belongs to bench/results)."""
    assert outcome["preview_shape"] == [24, 32, 3]
    print(f"second and third preview of 32x32: {outcome['warm_preview_seconds']}")


def test_compositor_shows_each_mode_and_its_cycles_is_the_scenes_own(outcome):
    """F12 in each mode shows the image the preview stored; in Cycles mode that image matches Cycles rendered
    apart (the engine set to Cycles, no compositor, the same 64 samples) within the noise of two seeds
    (measured 0.0 at the same seed; the seeds differ by 0.023, EEVEE's F12 by 0.151)."""
    assert outcome["f12_ssnrb_vs_refraction_in_mask"] < 0.02
    assert outcome["f12_ssnrb_vs_eevee_outside"] < 1e-4
    assert outcome["f12_eevee_vs_ssnrb_in_mask"] > 0.02
    assert outcome["f12_cycles_vs_reference"] < 1e-4
    spread = outcome["separate_cycles_seed_spread"]
    assert spread > 0.005  # two seeds at 64 samples do differ: the bound below is the noise, not zero
    assert outcome["f12_cycles_vs_separate_cycles"] <= 1.5 * spread
    assert outcome["f12_eevee_vs_separate_cycles"] > 3 * spread  # what a wrong image scores on this check


def test_a_preview_leaves_no_image_of_an_earlier_view(outcome):
    """After a preview with the EEVEE comparison and Cycles, one with neither: their images of the earlier view are
    gone, not shown as this one's."""
    assert outcome["images_after_a_plain_preview"] == ["SSNRB Preview"]


def test_preview_through_the_cli_handler(outcome):
    assert outcome["cli_preview"] == 0
    assert outcome["cli_files"] == ["preview.exr", "preview.png"]


def test_hybrid_preview_against_the_traced_oracle(outcome):
    """The hybrid B through the same shaded preview, on the opaque base from its start (its offset head begins
    at zero, so which pixels fall back no longer moves with the random draw).

    Where it uses the screen lookup it is scored between the shaded identity and oracle composites against
    Cycles; where it falls back to the object textures its texture is scored against the same textures read at
    the traced target's own UV, next to the UV straight behind the glass (ignoring refraction).
    """
    screen = _gap_closed(outcome, "hybrid", "screen_traced", shaded=True)
    traced = _gap_closed(outcome, "hybrid", "traced", shaded=True)
    print(f"hybrid closes {screen:.2f} of the shaded gap on its traced screen-lookup pixels, {traced:.2f} on all "
          f"traced pixels ({outcome['hybrid_fallback_pixels']} of {outcome['glass_pixels']} glass pixels fall back); "
          f"its fallback texture is {outcome['hybrid_fallback_vs_traced_uv']:.3f} from the traced UV's, the UV "
          f"straight behind {outcome['identity_uv_vs_traced_uv']:.3f} ({outcome['fallback_scored_pixels']} pixels)")
    assert outcome["hybrid_finite"]
    assert outcome["hybrid_valid_of_traced_valid"] >= 0.9
    assert outcome["glass_pixels"] - outcome["hybrid_fallback_pixels"] >= 10
    assert screen >= 0.5 and traced >= 0.5  # the preview's own bound
    assert outcome["fallback_scored_pixels"] >= 5
    assert outcome["hybrid_fallback_vs_traced_uv"] < 0.8 * outcome["identity_uv_vs_traced_uv"]
    assert outcome["hybrid_vs_eevee_in_mask"] > 0.02
    assert outcome["hybrid_vs_eevee_outside_max"] == 0.0


def test_the_preview_is_closer_to_cycles_than_eevee_at_its_best(outcome):
    """Absolute, against Cycles 64 spp at the render's own size: inside the glass and over the whole frame."""
    preview, eevee = outcome["preview_vs_cycles_in_glass"], outcome["eevee_vs_cycles_in_glass"]
    print(f"in the glass: preview {preview:.4f}, EEVEE at its best {eevee:.4f}, lookup only "
          f"{outcome['lookup_only_vs_cycles_in_glass']:.4f}, without Fresnel {outcome['without_fresnel_vs_cycles_in_glass']:.4f}"
          f", without tint {outcome['without_tint_vs_cycles_in_glass']:.4f}; whole frame {outcome['preview_vs_cycles_whole']:.4f}"
          f" vs {outcome['eevee_vs_cycles_whole']:.4f}")
    assert preview < PREVIEW_OVER_EEVEE * eevee
    assert outcome["preview_vs_cycles_whole"] < outcome["eevee_vs_cycles_whole"]


def test_the_shaded_preview_lies_between_identity_and_oracle_and_needs_fresnel_and_tint(outcome):
    """Identity, oracle and preview share one shading (Fresnel, reflection, absorption). The broken variants:
    the preview without the tint lands beyond the identity; without Fresnel, on the shaded pixels of the slab
    seen at a grazing angle (where reflection matters most), it is worse than with it."""
    identity, oracle = outcome["identity_shaded_vs_cycles_in_glass"], outcome["oracle_shaded_vs_cycles_in_glass"]
    preview = outcome["preview_vs_cycles_in_glass"]
    print(f"shaded: identity {identity:.4f}, preview {preview:.4f}, oracle {oracle:.4f}; without tint "
          f"{outcome['without_tint_vs_cycles_in_glass']:.4f}; on the slab: preview {outcome['preview_vs_cycles_on_slab']:.4f}"
          f", without Fresnel {outcome['without_fresnel_vs_cycles_on_slab']:.4f}, EEVEE {outcome['eevee_vs_cycles_on_slab']:.4f}")
    assert preview <= identity
    assert outcome["without_tint_vs_cycles_in_glass"] > identity
    assert outcome["slab_shaded_pixels"] > 15
    # measured 0.90 of the variant's error (0.97 with the old lit image); the variant itself (Fresnel planted out)
    # scores 1.000. Both read the same network and renders, so the ratio moves only with the shading
    assert outcome["preview_vs_cycles_on_slab"] < 0.985 * outcome["without_fresnel_vs_cycles_on_slab"]


def test_a_non_black_world_stays_in_the_preview(outcome):
    """Where the sky shows, the preview keeps Cycles' brightness (a black world read 0.37x before the film kept
    the world)."""
    assert outcome["sky_pixels"] > 20
    ratios = outcome["sky_over_cycles"]
    print(f"sky over Cycles: {ratios}")
    for name in ("preview", "eevee", "lit"):
        assert 0.8 < ratios[name] < 1.25, name


def test_a_tinted_glass_keeps_its_tint(outcome):
    """Green over red inside the absorbing sphere: the preview's follows Cycles', the untinted variant's does not."""
    ratio = outcome["green_over_red_in_glass"]
    print(f"G/R in the glass: {ratio}")
    assert ratio["cycles"] > 1.5
    assert abs(np.log(ratio["preview"] / ratio["cycles"])) < np.log(TINT_RATIO_TOLERANCE)
    assert abs(np.log(ratio["without_tint"] / ratio["cycles"])) > np.log(TINT_RATIO_TOLERANCE)
