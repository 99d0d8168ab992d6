"""Pivot calibration of a stylus tip (linear least squares, as IGSIO's vtkIGSIOPivotCalibrationAlgo).

With the tip resting in a divot while the tool turns, every pose i satisfies R_i p_tip + t_i = p_pivot, so
[R_i | −I] [p_tip; p_pivot] = −t_i (3 rows per pose), solved in the least-squares sense.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import RegistrationInputError
from .rigid import homogeneous, rotation_angle_deg

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

MAX_PIVOT_RMSE_MM = 1.0  # failed above this: the tip slipped or the tool is bent


@dataclass(frozen=True, eq=False)
class PivotResult:
    matrix: FloatArray  # StylusTipToStylus 4x4; translation = tip in the tool frame, +Z along the shaft to the tip
    tip_in_tool: FloatArray  # (3,)
    pivot_point: FloatArray  # (3,) in the reference (or tracker) frame of the poses
    rmse_mm: float  # RMS distance of each pose's tip position from the pivot point
    rotation_spread_deg: float  # largest rotation of any pose away from the mean orientation
    warnings: tuple[str, ...]
    status: str  # "ok" | "failed"
    residuals_mm: FloatArray | None = None  # (K,) per pose


def pivot_calibration(tool_to_reference: ArrayLike, *, min_rotation_deg: float = 15.0) -> PivotResult:
    """Tip offset from K ≥ 4 poses (K, 4, 4) of a tool pivoting about a fixed point; refuses too little rotation."""
    try:
        poses = np.asarray(tool_to_reference, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise RegistrationInputError(f"poses: not numeric ({error})") from error
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise RegistrationInputError(
            f"poses: expected a (K, 4, 4) array of matrices, got shape {poses.shape}"
        )
    if poses.shape[0] < 4:
        raise RegistrationInputError(f"pivot calibration needs at least 4 poses, got {poses.shape[0]}")
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
    if bad.size:
        raise RegistrationInputError(
            f"poses {', '.join(str(i + 1) for i in bad[:10])} contain NaN or infinity"
        )
    rotations, translations = poses[:, :3, :3], poses[:, :3, 3]
    orthogonality = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    if (orthogonality > 1e-4).any() or (np.linalg.det(rotations) < 0).any():
        worst = int(np.argmax(orthogonality))
        raise RegistrationInputError(f"pose {worst + 1} does not hold a rotation in its upper-left 3x3 block")

    spread = _rotation_spread_deg(rotations)
    if spread < min_rotation_deg:
        raise RegistrationInputError(
            f"the tool turned only {spread:.1f} degrees (at least {min_rotation_deg:g} needed): pivot the stylus "
            "further about its tip in every direction"
        )
    count = poses.shape[0]
    system = np.zeros((3 * count, 6))
    system[:, :3] = rotations.reshape(3 * count, 3)
    system[:, 3:] = -np.tile(np.eye(3), (count, 1))
    solution, *_ = np.linalg.lstsq(system, -translations.reshape(-1), rcond=None)
    tip = np.asarray(solution[:3], dtype=np.float64)
    pivot = np.asarray(solution[3:], dtype=np.float64)
    tips = np.einsum("kij,j->ki", rotations, tip) + translations
    residuals = np.linalg.norm(tips - pivot, axis=1)
    rmse = float(np.sqrt(np.mean(residuals**2)))

    warnings: list[str] = []
    status = "ok"
    if rmse > MAX_PIVOT_RMSE_MM:
        status = "failed"
        warnings.append(
            f"pivot RMSE {rmse:.2f} mm exceeds {MAX_PIVOT_RMSE_MM:g} mm: the tip moved in the divot or the tool is bent"
        )
    worst = int(np.argmax(residuals))
    if residuals[worst] > 3.0 * max(rmse, 1e-9) and residuals[worst] > 0.5:
        warnings.append(f"pose {worst + 1} is {residuals[worst]:.2f} mm from the pivot point (possible slip)")
    log.debug("pivot calibration: %d poses, spread %.1f deg, RMSE %.3f mm", count, spread, rmse)
    return PivotResult(
        matrix=homogeneous(_tip_frame(tip), tip),
        tip_in_tool=tip,
        pivot_point=pivot,
        rmse_mm=rmse,
        rotation_spread_deg=spread,
        warnings=tuple(warnings),
        status=status,
        residuals_mm=residuals,
    )


def _rotation_spread_deg(rotations: FloatArray) -> float:
    """Largest angle between any pose's orientation and the chordal mean orientation."""
    u, _, vt = np.linalg.svd(rotations.sum(axis=0))
    mean = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0]) @ vt
    return max(rotation_angle_deg(mean.T @ r) for r in rotations)


def _tip_frame(tip: FloatArray) -> FloatArray:
    """PLUS convention: +Z from the marker toward the tip, X from the marker's X (Gram-Schmidt), Y = Z × X."""
    length = float(np.linalg.norm(tip))
    if length < 1e-6:
        return np.eye(3)
    z = tip / length
    x_seed = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = x_seed - (x_seed @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])
