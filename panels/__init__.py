"""Panels: the SSNRB sidebar tab and the object's SSNRB properties."""

from .object_panel import SSNRB_PT_object
from .sidebar import SSNRB_PT_dataset, SSNRB_PT_main

CLASSES = (SSNRB_PT_main, SSNRB_PT_dataset, SSNRB_PT_object)
