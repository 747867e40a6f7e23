"""Panels: the SSNRB sidebar tab, the object's SSNRB properties, the add-on preferences."""

from .object_panel import SSNRB_PT_object
from .preferences import SSNRB_AddonPreferences
from .sidebar import SSNRB_PT_dataset, SSNRB_PT_main, SSNRB_PT_preview, SSNRB_PT_render, SSNRB_PT_training

CLASSES = (SSNRB_AddonPreferences, SSNRB_PT_main, SSNRB_PT_dataset, SSNRB_PT_training, SSNRB_PT_preview,
           SSNRB_PT_render, SSNRB_PT_object)
