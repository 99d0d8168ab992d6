"""Check a planned landmark set before any point is collected (Fitzpatrick's expected TRE, eq. 46)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._checks import as_points, as_positive
from .errors import RegistrationInputError
from .model import PreparedModel
from .tre import expected_tre

FloatArray = NDArray[np.float64]

MAX_PLAN_TRE_MM = 2.0  # failed above this (worst target)
COLLINEAR_RATIO = 0.1  # second / first principal RMS spread below this: nearly collinear
CLUSTER_FRACTION = 0.15  # RMS spread below this fraction of the model diameter: clustered
FAR_FACTOR = 1.5  # a target further from the landmark centroid than this x the landmarks' RMS radius: far


@dataclass(frozen=True, eq=False)
class PlanCheck:
    expected_tre_mm: float  # worst over the targets (the model centre by default)
    weakest_direction: FloatArray  # (3,) unit: the principal axis the landmarks spread least along
    warnings: tuple[str, ...]
    status: str  # "ok" | "failed"
    expected_tre_per_target_mm: FloatArray | None = None
    expected_tre_max_mm: float = 0.0  # worst over the model's vertices


def check_plan(
    model: PreparedModel,
    planned_landmarks: ArrayLike,
    *,
    fle_mm: float = 1.5,
    targets: ArrayLike | None = None,
) -> PlanCheck:
    """Expected TRE of landmark-only registration with ``planned_landmarks`` (model RAS), with plan warnings."""
    points = as_points("planned landmarks", planned_landmarks, min_count=3)
    fle = as_positive("fle_mm", fle_mm)
    where = model.centroid[None, :] if targets is None else as_points("targets", targets, min_count=1)
    warnings: list[str] = []
    status = "ok"
    centred = points - points.mean(axis=0)
    _, singular, axes = np.linalg.svd(centred, full_matrices=False)
    spread = singular / np.sqrt(points.shape[0])
    if spread[1] < 1e-3:
        raise RegistrationInputError(
            f"planned landmarks: the {points.shape[0]} points are collinear or coincident; a rotation about their "
            "line is undetermined"
        )
    if spread[1] < COLLINEAR_RATIO * spread[0]:
        status = "failed"
        warnings.append(
            f"landmarks nearly collinear (spread {spread[1]:.1f} mm across vs {spread[0]:.1f} mm along their line): "
            "move one well off the line"
        )
    radius = float(np.sqrt((centred**2).sum(axis=1).mean()))
    if radius < CLUSTER_FRACTION * model.diameter_mm:
        warnings.append(
            f"landmarks clustered: RMS radius {radius:.1f} mm on a {model.diameter_mm:.0f} mm model; spread them out"
        )
    far = np.linalg.norm(where - points.mean(axis=0), axis=1)
    if (far > FAR_FACTOR * radius).any():
        warnings.append(
            f"target {int(np.argmax(far)) + 1} lies {far.max():.1f} mm from the landmarks' centre, beyond "
            f"{FAR_FACTOR:g}x their {radius:.1f} mm radius: place landmarks around the region of interest"
        )
    per_target = expected_tre(points, where, fle)
    worst_on_model = float(expected_tre(points, model.tre_sample, fle).max())
    if per_target.max() > MAX_PLAN_TRE_MM:
        status = "failed"
        warnings.append(f"expected TRE {per_target.max():.2f} mm exceeds {MAX_PLAN_TRE_MM:g} mm")
    if points.shape[0] < 4:
        warnings.append("only 3 landmarks: a wrong one cannot be detected; plan at least 4")
    direction = axes[-1] * (1.0 if axes[-1][np.argmax(np.abs(axes[-1]))] > 0 else -1.0)
    return PlanCheck(
        expected_tre_mm=float(per_target.max()),
        weakest_direction=np.asarray(direction, dtype=np.float64),
        warnings=tuple(warnings),
        status=status,
        expected_tre_per_target_mm=per_target,
        expected_tre_max_mm=worst_on_model,
    )
