"""NoiseTail: solve raw, unlabeled optical mocap marker clouds onto an SMPL-topology armature.

``core`` is bpy-free (numpy, scipy, onnxruntime); ``blender`` is the only package that imports
bpy and is imported only when Blender registers the add-on.
"""

__version__ = "0.1.0"


def register():
    from .blender import register as register_blender

    register_blender()


def unregister():
    from .blender import unregister as unregister_blender

    unregister_blender()
