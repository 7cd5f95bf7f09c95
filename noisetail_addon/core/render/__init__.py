"""Input representation of the solver (numpy only, bpy-free): normalization of a raw marker cloud
into the unit cube and its two orthographic depth-map views, plus the inverse mapping (view
coordinates -> normalized 3D -> metres). Single source of truth at run time; the training mirror
``training/synth/render_torch.py`` repeats the same arithmetic in torch."""

from .normalize import (  # noqa: F401
    CUBE_CENTRE, FILL, MEDIAN, MIN_SCALE, OUTLIER_GATE, POINT_INPUT_MARGIN, ROBUST_QUANTILE, NormalizationParams,
    masked_quantile, normalization_params, normalized_cloud, visible_mask,
)
from .views import (  # noqa: F401
    DEFAULT_RESOLUTION, EMPTY_DEPTH, MIN_SPLAT_RADIUS, NUM_VIEWS, PAPER_RESOLUTION, PIXEL_CENTRE,
    SPLAT_RADIUS_FRACTION, VIEW_AXES, VIEW_NAMES, RenderConfig, expected_uv, fuse_views, landmark_uv,
    pixel_centres, pixels_to_uv, render_depth, render_input, splat_offsets, splat_radius_squared,
    uv_to_pixels, view_coordinates, view_rotation,
)
