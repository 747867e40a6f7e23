"""The dataset and run-folder format: contract, EXR, camera, dataset folder, shards. Neither bpy nor torch."""
