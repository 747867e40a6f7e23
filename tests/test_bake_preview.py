"""Through the installed extension: roles set by properties, Bake, then the EEVEE preview against Cycles.

The preview is scored on the scene's glass mask between two composites of EEVEE's lit glass-free
image: identity (at the glass pixel itself) and oracle (at the target traced by
tests/reference_tracer.py through the scene meshes).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parent / "scripts" / "installed_bake_preview.py"


@pytest.fixture(scope="module")
def outcome(tmp_path_factory):
    work = tmp_path_factory.mktemp("installed")
    env = dict(os.environ, BLENDER_USER_EXTENSIONS=str(work / "ext"), BLENDER_USER_CONFIG=str(work / "config"))
    proc = subprocess.run([sys.executable, str(SCRIPT), str(work)], capture_output=True, text=True, env=env,
                          timeout=1200)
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


def _gap_closed(outcome, composite, where="in_glass"):
    """Share of the identity-to-oracle L1 gap (against Cycles, on the glass) that a composite closes."""
    identity, oracle = outcome[f"identity_vs_cycles_{where}"], outcome[f"oracle_vs_cycles_{where}"]
    return (identity - outcome[f"{composite}_vs_cycles_{where}"]) / (identity - oracle)


def test_the_identity_and_oracle_composites_frame_a_real_gap(outcome):
    """The references the preview is scored between: ignoring refraction is clearly worse than the traced lookup."""
    assert outcome["glass_pixels"] > 20 and outcome["traced_valid_pixels"] > 0.8 * outcome["glass_pixels"]
    assert outcome["oracle_vs_cycles_in_glass"] < 0.8 * outcome["identity_vs_cycles_in_glass"]


def test_preview_closes_half_the_identity_to_oracle_gap_and_changes_only_the_glass(outcome):
    """Scored on the scene's glass mask against Cycles, between the identity and the traced-oracle composites."""
    print(f"preview closes {_gap_closed(outcome, 'preview'):.2f} of the identity-to-oracle gap")
    # measured 1.19; above 1 because the oracle falls back to EEVEE on the 4 glass pixels the tracer misses
    assert _gap_closed(outcome, "preview") >= 0.65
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
    """The scene's render size (its larger side), not the dataset's; the warm seconds are printed, not asserted
    (speed belongs to bench/results)."""
    assert outcome["preview_shape"] == [32, 32, 3]
    print(f"second and third preview of 32x32: {outcome['warm_preview_seconds']}")


def test_compositor_plumbing_only_each_mode_shows_its_stored_image(outcome):
    """Plumbing, not accuracy: F12 in each mode shows the image the preview stored (Cycles against itself)."""
    assert outcome["f12_ssnrb_vs_refraction_in_mask"] < 0.02
    assert outcome["f12_ssnrb_vs_eevee_outside"] < 1e-4
    assert outcome["f12_eevee_vs_ssnrb_in_mask"] > 0.02
    assert outcome["f12_cycles_vs_reference"] < 1e-4


def test_preview_through_the_cli_handler(outcome):
    assert outcome["cli_preview"] == 0
    assert outcome["cli_files"] == ["preview.exr", "preview.png"]


def test_hybrid_preview_against_the_traced_oracle(outcome):
    """The hybrid closes the gap where it uses the screen lookup; its UV fallback shows unlit albedo.

    Where the hybrid B falls back to the object textures (most glass pixels after its short
    training here: its predicted depth is a few per cent too far, see ml/refraction/fallback.py), the
    preview shows their albedo, about twice as bright as the lit image, so over the whole glass
    the hybrid is worse than the identity composite; the bound there only keeps it from getting
    much worse than it is today: -1.17 and -1.77 measured with two initialisations of the same
    head (which of the 60 glass pixels fall back moves with the init).
    """
    print(f"hybrid closes {_gap_closed(outcome, 'hybrid', 'screen_lookup'):.2f} of the gap on its "
          f"screen-lookup pixels, {_gap_closed(outcome, 'hybrid'):.2f} on all the glass "
          f"({outcome['hybrid_fallback_pixels']} of {outcome['glass_pixels']} glass pixels fall back)")
    assert outcome["hybrid_finite"]
    assert outcome["hybrid_valid_of_traced_valid"] >= 0.9
    assert outcome["glass_pixels"] - outcome["hybrid_fallback_pixels"] >= 10
    assert _gap_closed(outcome, "hybrid", "screen_lookup") >= 0.45  # measured 0.62 and 0.65; one pixel off: 0.36
    assert _gap_closed(outcome, "hybrid") >= -2.25
    assert outcome["hybrid_vs_eevee_in_mask"] > 0.02
    assert outcome["hybrid_vs_eevee_outside_max"] == 0.0
