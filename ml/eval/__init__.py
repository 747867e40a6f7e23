"""Metrics (R-buffer, image, perceptual), the Table-1 evaluation and its report."""
