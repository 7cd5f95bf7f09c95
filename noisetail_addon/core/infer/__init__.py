"""Landmark inference (numpy + onnxruntime, bpy-free): raw marker clouds -> landmarks + sigma.

``LandmarkModel(path, threads=2)`` loads an ONNX model written by ``training/export.py`` and its
metadata; ``predict(clouds)`` normalizes and renders with ``core.render`` (the code training
mirrors), runs the graph and maps the landmarks back to world units."""

from .model import (  # noqa: F401
    ASSET_MODELS, CONFIDENCE_SCALE_M, DEFAULT_MODEL_NAME, LandmarkEstimate, LandmarkModel, ModelFormatError,
    ModelMetadata, confidence_from_sigma, default_model_path, pad_clouds,
)
