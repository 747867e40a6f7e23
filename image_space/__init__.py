"""Image-space refraction without weights, in numpy: the layer that training and Blender share.

Neither bpy nor torch: the analytic prior (analytic_prior.py) and the W2S projection it needs
(projection.py) run the same code in the trainer (ml/refraction/analytic.py wraps them for
tensors) and in a stock Blender's Python (the preview), so what B was trained on is what the
preview feeds it. glass_slots.py packs B's glass layers into depth peels for the preview, as B's
own graph does (ml/models/blocks.glass_slots).
"""
