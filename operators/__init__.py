"""Operators: each one gathers its settings and calls a plain function of ssnrb_addon."""

from .bake import SSNRB_OT_bake, SSNRB_OT_cancel_bake
from .export import SSNRB_OT_export_dataset
from .preview import SSNRB_OT_preview
from .render_animation import SSNRB_OT_render_animation
from .trainer_setup import SSNRB_OT_dismiss_trainer_plan, SSNRB_OT_setup_trainer

CLASSES = (SSNRB_OT_export_dataset, SSNRB_OT_bake, SSNRB_OT_cancel_bake, SSNRB_OT_preview, SSNRB_OT_render_animation,
           SSNRB_OT_setup_trainer, SSNRB_OT_dismiss_trainer_plan)
