"""The format layer: files both sides read and write, importable with neither bpy nor torch.

Blender's Python has no torch and the trainer's has no bpy; whatever both must agree on
(run-folder file names, logs, checkpoint configs, the ONNX metadata keys) lives here,
in plain Python and numpy.
"""
