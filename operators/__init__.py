"""Operators: each one gathers its settings and calls a plain function of ssnrb_addon."""

from .export import SSNRB_OT_export_dataset

CLASSES = (SSNRB_OT_export_dataset,)
