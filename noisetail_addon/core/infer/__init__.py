"""Landmark inference (numpy + onnxruntime, bpy-free): raw marker clouds -> landmarks + sigma.

``LandmarkModel(path, threads=2)`` loads an ONNX model written by ``training/export.py`` and its
metadata; ``predict(clouds)`` normalizes and renders with ``core.render`` (the code training
mirrors), runs the graph and maps the landmarks back to world units.

``limb_ambiguity(model, clouds)`` (``selfcheck``): per limb pair ("legs", "arms", "feet") how likely
the network's left/right labels are swapped, for the tracking solve to try the swap.
``real_check``: the network's per-limb landing shares and swap rates on a real labeled take."""

from .model import (  # noqa: F401
    ASSET_MODELS, CONFIDENCE_SCALE_M, DEFAULT_MODEL_NAME, LandmarkEstimate, LandmarkModel, ModelFormatError,
    ModelMetadata, confidence_from_sigma, default_model_path, pad_clouds,
)
from .selfcheck import LimbSideCheck, limb_ambiguity, side_check_for  # noqa: F401,E402
