"""Registration algorithms: pure functions on numpy arrays (mm) returning frozen result objects."""

from .errors import RegistrationInputError
from .model import PreparedModel, distance_stats, prepare_model, surface_distances
from .paired_point import PairedPointResult, register_paired_points, rigid_fit
from .pivot import PivotResult, pivot_calibration
from .plan import PlanCheck, check_plan
from .surface import SurfaceOptions, SurfaceResult, register_surface
from .tre import expected_tre, tre_from_covariance

__all__ = [
    "PairedPointResult",
    "PivotResult",
    "PlanCheck",
    "PreparedModel",
    "RegistrationInputError",
    "SurfaceOptions",
    "SurfaceResult",
    "check_plan",
    "distance_stats",
    "expected_tre",
    "pivot_calibration",
    "prepare_model",
    "register_paired_points",
    "register_surface",
    "rigid_fit",
    "surface_distances",
    "tre_from_covariance",
]
