"""The networks (B, the CrystalNet-like peer, R), their losses, checkpoints and inference."""
