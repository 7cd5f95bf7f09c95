"""Marker layouts as data, and the landmarks (markers + joints) a layout defines on a body."""

from .layout import (  # noqa: F401
    ASSET_LAYOUTS, DEFAULT_DISTANCE_FROM_SKIN, Layout, LayoutError, LayoutMarker, load_layout,
    resolve_layout_path,
)
from .landmarks import LayoutLandmarks  # noqa: F401
