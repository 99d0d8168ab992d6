"""A small simulated procedure on the femur: true pose, noisy surface points, touched landmarks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from registration_service.algorithms import PreparedModel

FloatArray = NDArray[np.float64]


def random_pose(rng: np.random.Generator, translation_mm: float = 100.0) -> FloatArray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    matrix = np.eye(4)
    matrix[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    matrix[:3, 3] = rng.normal(scale=translation_mm, size=3)
    return matrix


def to_frame(matrix: FloatArray, points: FloatArray) -> FloatArray:
    """Points mapped by the inverse of ``matrix`` (model RAS -> reference frame when matrix is ReferenceToRas)."""
    return np.asarray((points - matrix[:3, 3]) @ matrix[:3, :3], dtype=np.float64)


def apply(matrix: FloatArray, points: FloatArray) -> FloatArray:
    return np.asarray(points @ matrix[:3, :3].T + matrix[:3, 3], dtype=np.float64)


@dataclass(frozen=True)
class Case:
    true: FloatArray  # reference -> model
    surface: FloatArray  # reference frame
    surface_normals: FloatArray  # model frame, outward
    landmarks_measured: FloatArray
    landmarks_planned: FloatArray


BONE_Z_MAX_MM = 58.0  # the flat cap at z ≈ 63 mm is not bone
LANDMARKS = np.array([[40.4, 4.4, -3.9], [-39.1, -14.6, -39.4], [-7.0, 4.6, 50.0], [-12.9, 4.4, 4.3]])


def surface_sample(
    model: PreparedModel, rng: np.random.Generator, count: int, centre: FloatArray, radius: float
) -> tuple[FloatArray, FloatArray]:
    """Uniform-by-area points on the bone within ``radius`` of ``centre``, with their face normals."""
    corners = model.vertices[model.triangles]
    centres = corners.mean(axis=1)
    eligible = np.flatnonzero(
        (np.linalg.norm(centres - centre, axis=1) < radius) & (corners[:, :, 2].max(axis=1) < BONE_Z_MAX_MM)
    )
    p = model.face_areas[eligible] / model.face_areas[eligible].sum()
    faces = eligible[rng.choice(eligible.size, size=count, p=p)]
    a, b = rng.random(count), rng.random(count)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    c = corners[faces]
    points = c[:, 0] + a[:, None] * (c[:, 1] - c[:, 0]) + b[:, None] * (c[:, 2] - c[:, 0])
    return points, model.face_normals[faces]


def make_case(
    model: PreparedModel,
    rng: np.random.Generator,
    *,
    count: int = 20,
    noise_mm: float = 0.25,
    landmark_error_mm: float = 1.5,
    patch_centre: FloatArray | None = None,
    patch_radius: float = 45.0,
    landmarks_on_bone: bool = True,
) -> Case:
    """Landmarks on the bone are misplaced along the surface (RMS ``landmark_error_mm``), then tracker noise is
    added; ``landmarks_on_bone=False`` draws the error isotropically in 3D (not touched on the bone)."""
    true = random_pose(rng)
    centre = LANDMARKS[0] if patch_centre is None else patch_centre
    points, normals = surface_sample(model, rng, count, centre, patch_radius)
    noisy = points + rng.normal(scale=noise_mm / np.sqrt(3), size=points.shape)
    planned, _ = model.closest_points(LANDMARKS)
    if landmarks_on_bone:
        _, normals_at = model.smooth_normals(planned)
        offset = rng.normal(scale=landmark_error_mm / np.sqrt(2), size=planned.shape)
        offset -= (offset * normals_at).sum(axis=1, keepdims=True) * normals_at
        touched = model.closest_points(planned + offset)[0]
    else:
        touched = planned + rng.normal(scale=landmark_error_mm / np.sqrt(3), size=planned.shape)
    touched += rng.normal(scale=noise_mm / np.sqrt(3), size=planned.shape)
    return Case(true, to_frame(true, noisy), normals, to_frame(true, touched), planned)


def target_error(
    model: PreparedModel, estimate: FloatArray, true: FloatArray, targets: FloatArray
) -> FloatArray:
    """Distance at each model-space target between where ``estimate`` and ``true`` put it."""
    return np.asarray(
        np.linalg.norm(apply(estimate, to_frame(true, targets)) - targets, axis=1), dtype=np.float64
    )
