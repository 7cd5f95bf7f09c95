"""NoiseTail core: bpy-free (numpy, scipy, onnxruntime only); usable and testable without Blender."""
