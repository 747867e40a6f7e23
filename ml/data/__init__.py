"""Datasets for torch: B's inputs and targets per frame, R's beauty frames, training crops."""
