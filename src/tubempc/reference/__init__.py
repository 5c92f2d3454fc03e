"""Reference paths and preview-point tracking errors."""

from tubempc.reference.paths import (
    DEFAULT_DS,
    Path,
    circle,
    double_lane_change,
    lane_change_length_for,
    path_from_curvature,
    s_curve,
    straight,
)
from tubempc.reference.preview import TrackingErrors, curvature_preview, tracking_errors

__all__ = [
    "DEFAULT_DS",
    "Path",
    "TrackingErrors",
    "circle",
    "curvature_preview",
    "double_lane_change",
    "lane_change_length_for",
    "path_from_curvature",
    "s_curve",
    "straight",
    "tracking_errors",
]
