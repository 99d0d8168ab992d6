"""Rigid-transform functions against scipy's reference rotations."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from registration_service.algorithms.rigid import invert, rotation_angle_deg, rotation_from_vector, skew


def test_rotation_from_vector_matches_scipy_including_tiny_and_zero_angles() -> None:
    rng = np.random.default_rng(50)
    vectors = rng.normal(size=(40, 3)) * np.repeat([[2.0], [1e-9], [0.0], [1e-3]], 10, axis=0)
    np.testing.assert_allclose(
        rotation_from_vector(vectors), Rotation.from_rotvec(vectors).as_matrix(), atol=1e-14
    )
    assert abs(rotation_angle_deg(rotation_from_vector(np.array([0.0, 0.0, np.radians(30.0)]))) - 30.0) < 1e-9


def test_skew_is_the_cross_product_and_invert_undoes_a_pose() -> None:
    rng = np.random.default_rng(51)
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=1).as_matrix()
    pose[:3, 3] = [10.0, -20.0, 5.0]
    np.testing.assert_allclose(invert(pose) @ pose, np.eye(4), atol=1e-12)
