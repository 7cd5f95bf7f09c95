"""Landmark models: the paper's UNet (``unet``), heatmaps -> 3D landmarks (``landmarks``), the
point-attention family (``points``), cost model (``flops``). Named architectures in ``MODEL_PRESETS`` ("paper", "realtime", candidates)."""

from .landmarks import ExportWrapper, LandmarkNet, build_model, centre_of_mass, fuse_sigma, spatial_softmax  # noqa: F401
from .points import POINT_PRESETS, PointConfig, PointExportWrapper, PointLandmarkNet, point_macs  # noqa: F401
from .unet import (  # noqa: F401
    MODEL_PRESETS, ModelSpec, UNet, UNetConfig, config_from_dict, count_macs, gflops, model_config, parameter_count,
)
