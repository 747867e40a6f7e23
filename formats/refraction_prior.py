"""The analytic refraction prior's vocabulary: options, reason codes, the layout of B's ``prior`` input.

The prior itself is image_space/analytic_prior.py (numpy, run by training through
ml/refraction/analytic.py and by the Blender preview); its readers (score, the gate, B's
input and the ONNX metadata) name its reasons and channels from here.
"""

from __future__ import annotations

from dataclasses import dataclass

REASON_OK = 0
REASON_OFF_SCREEN = 1
REASON_NO_HIT = 2
REASON_TIR = 3
REASON_NAMES = {REASON_OK: "ok", REASON_OFF_SCREEN: "off-screen", REASON_NO_HIT: "no hit",
                REASON_TIR: "total internal reflection"}

CREASE_COSINE = 0.9  # taps whose normals differ by more than ~25 degrees straddle a crease
CONVERGED = 1e-7  # refinement stops once no ray moves by more than this fraction of the scene diagonal
# an opaque pixel is a silhouette where a 4-neighbour's surface lies more than SILHOUETTE_JUMP of its hit radius
# behind it (or the neighbour shows none); there a march hit must lie within SILHOUETTE_REACH pixel footprints
# (bench/results/design_choices.md, "Silhouettes in the march")
SILHOUETTE_JUMP = 3.0
SILHOUETTE_REACH = 2.0
EPS = 1e-6

# B's `prior` input (ml/refraction/prior.prior_channels): channels in this order
PRIOR_LAYOUT = (("position", 3), ("ndc", 2), ("valid", 1), ("off_screen", 1), ("no_hit", 1), ("tir", 1))
PRIOR_CHANNELS = sum(count for _, count in PRIOR_LAYOUT)
PRIOR_POSITION = slice(0, 3)
PRIOR_NDC = slice(3, 5)


@dataclass(frozen=True)
class AnalyticOptions:
    """Knobs of the prior; the defaults are the measured choice (bench/results/analytic.md).

    ``exit_steps`` / ``hit_steps``: refinement steps of the glass exit and of a march hit;
    ``samples``: march steps per ray, spread over its on-screen length (so the stride in
    pixels grows with the resolution and the ray's length);
    ``tir_retries``: reflections tried after a total internal reflection before the pixel is
    marked; ``max_traversals``: glass objects a path may cross; ``chunk``: steps marched
    before rays that hit are dropped. ``bilinear`` False reads the buffers at the nearest
    pixel and takes the surface point read there as the hit (no tangent-plane step): the
    ablation the issue measured; ``tap_planes`` False uses only the bilinear-mean plane;
    ``seam_crossings`` False finds a march hit only where the ray crosses one pixel's tangent plane within a
    step, not where it passes from in front of one pixel's plane to behind the next one's (the ablation).
    ``mesh_reflections``: total internal reflections a ray follows inside a glass object whose
    triangles the inputs carry (``glass_mesh``, image_space/mesh_trace.py) before it is marked.
    """

    exit_steps: int = 5
    hit_steps: int = 4
    samples: int = 64
    tir_retries: int = 2
    max_traversals: int = 4
    chunk: int = 16
    bilinear: bool = True
    tap_planes: bool = True
    seam_crossings: bool = True
    mesh_reflections: int = 8
