"""SSNRB machine learning: runs in any Python with torch and numpy, never imports bpy.

Submodules are imported on demand, so reading the dataset contract needs only numpy.
"""
