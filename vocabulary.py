"""The names users type and pick: methods, sizes, presets, architectures, one list each.

The CLI's choices, the Blender UI's enums and the model registries all read from here
(neither bpy nor torch), and tests/test_vocabulary.py checks that they agree.
"""

from __future__ import annotations

# what B predicts, by method (DESIGN §4); the `analytic` prior and the references need no B
GENERATOR_METHODS = ("ssnrb", "screen", "uv", "hybrid")
# R's methods: one per B method, plus GlassNet (R with no R-buffer)
RENDERER_METHODS = GENERATOR_METHODS + ("glassnet",)
# R-buffers without a trained B: the traced target (oracle), the glass pixel itself (identity), the
# image-space refraction prior (analytic, ml/refraction/analytic.py)
REFERENCE_METHODS = ("oracle", "identity", "analytic", "hybrid_oracle")

# model sizes, smallest first (ml/models/generator.py maps each to a width and depth)
SIZES = ("xs", "s", "m", "l")
AUTO_SIZE = "auto"
# B with no network: its base alone (the analytic prior, or the point straight behind the glass), no training
BASE_ONLY_SIZE = "none"
TRAIN_SIZES = (BASE_ONLY_SIZE,) + SIZES + (AUTO_SIZE,)  # what `train --size` and the Bake's Model Size offer
# what B's head adds its offset to: the opaque position at the pixel, the analytic prior, nothing
GENERATOR_BASES = ("opaque", "analytic", "none")
# B's layouts: ours (GlassNet's) and the CrystalNet-like peer (uv only)
ARCHITECTURES = ("glassnet", "crystalnet")
# how B reads several glass objects: packed into depth peels (ml/models/blocks.glass_slots) or one pass each;
# auto packs above PEELS_ABOVE_OBJECTS objects (bench/results/design_choices.md: one pass each measured better on 5 gems)
GLASS_LAYER_MODES = ("auto", "peels", "objects")
PEELS_ABOVE_OBJECTS = 8
# what R sees in training: the ground-truth R-buffer or B's predictions
RBUFFER_SOURCES = ("truth", "predicted")
LR_SCHEDULES = ("cosine", "onecycle")  # ml/train/loop.learning_rate
# R's output form: "factored" multiplies the textures R receives (albedo, R-buffer) by a predicted
# shading and adds a predicted term; "direct" predicts the image itself (the first version)
RENDERER_HEADS = ("factored", "direct")

# export presets: (resolution, frames, beauty spp)
PRESETS = {  # reference_spp: the test frames' reference beauty (export --reference-spp)
    "draft": {"resolution": 64, "frames": 128, "spp": 16, "reference_spp": 1024},
    "standard": {"resolution": 128, "frames": 800, "spp": 64, "reference_spp": 1024},
    "paper": {"resolution": 256, "frames": 3000, "spp": 256, "reference_spp": 1024},
}
SCENE_TEMPLATES = ("bunny", "buddha", "hemisphere", "tinted", "frosted", "gem")
DEVICES = ("auto", "cpu", "cuda")
