"""Local retina geometry: the regularised weighted ellipsoid fit, point sampling through a
predictor, the parameter covariance, and the linearised chance constraint.

Pure numerics (numpy/scipy); knows nothing of the simulator.  Units mm, robot frame.
"""

from __future__ import annotations

from retnav.geometry.chance import ChanceConstraint
from retnav.geometry.ellipsoid import (
    DEFAULT_LAM,
    DEFAULT_LAM_ALGEBRAIC,
    Ellipsoid,
    ellipsoid_from_quadric,
    fit_ellipsoid,
    li_griffiths_constraint,
)
from retnav.geometry.sampling import (
    Predictor,
    Sigma2Table,
    points_from_predictions,
    sample_goal_pixels,
    sample_points,
)
from retnav.geometry.uncertainty import (
    GeometryEstimate,
    estimate_from_predictor,
    estimate_geometry,
    estimate_geometry_repeated,
)

__all__ = [
    "DEFAULT_LAM",
    "DEFAULT_LAM_ALGEBRAIC",
    "ChanceConstraint",
    "Ellipsoid",
    "GeometryEstimate",
    "Predictor",
    "Sigma2Table",
    "ellipsoid_from_quadric",
    "estimate_from_predictor",
    "estimate_geometry",
    "estimate_geometry_repeated",
    "fit_ellipsoid",
    "li_griffiths_constraint",
    "points_from_predictions",
    "sample_goal_pixels",
    "sample_points",
]
