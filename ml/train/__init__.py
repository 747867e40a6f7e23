"""The one training loop and the two trainers (B, R), the size ladder, data-parallel training."""
