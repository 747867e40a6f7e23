"""Blender-side core: scene roles, variation applied to the scene, Cycles passes, export."""
