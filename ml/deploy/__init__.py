"""Trained networks out of torch: ONNX files for the Blender preview and game engines."""
