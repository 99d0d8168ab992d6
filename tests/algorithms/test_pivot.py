"""Pivot calibration on synthetic poses around a known tip and pivot point."""

from __future__ import annotations

import numpy as np
import pytest

from registration_service.algorithms import RegistrationInputError, pivot_calibration

TIP = np.array([1.5, -2.0, -160.0])  # tip in the marker frame, mm
PIVOT = np.array([20.0, -35.0, -1200.0])  # divot in the tracker frame


def _poses(rng: np.random.Generator, count: int, spread_deg: float, noise_mm: float = 0.0) -> np.ndarray:
    poses = np.zeros((count, 4, 4))
    for i in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(-spread_deg, spread_deg))
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        poses[i, :3, :3] = rotation
        poses[i, :3, 3] = PIVOT - rotation @ TIP + rng.normal(scale=noise_mm / np.sqrt(3), size=3)
        poses[i, 3, 3] = 1.0
    return poses


def test_recovers_tip_and_pivot_exactly_without_noise() -> None:
    result = pivot_calibration(_poses(np.random.default_rng(40), 20, 30.0))
    np.testing.assert_allclose(result.tip_in_tool, TIP, atol=1e-8)
    np.testing.assert_allclose(result.pivot_point, PIVOT, atol=1e-8)
    np.testing.assert_allclose(result.matrix[:3, 3], TIP, atol=1e-8)
    z_axis = result.matrix[:3, 2]
    np.testing.assert_allclose(z_axis, TIP / np.linalg.norm(TIP), atol=1e-12)  # +Z from the marker to the tip
    np.testing.assert_allclose(result.matrix[:3, :3] @ result.matrix[:3, :3].T, np.eye(3), atol=1e-12)
    assert result.rmse_mm < 1e-8 and result.status == "ok"
    assert result.rotation_spread_deg > 15


def test_noisy_poses_give_the_tip_within_the_noise() -> None:
    rng = np.random.default_rng(41)
    errors = []
    for _ in range(20):
        result = pivot_calibration(_poses(rng, 100, 30.0, noise_mm=0.25))
        errors.append(np.linalg.norm(result.tip_in_tool - TIP))
        assert result.rmse_mm == pytest.approx(0.25, rel=0.25)
        assert result.status == "ok"
    assert np.sqrt(np.mean(np.square(errors))) < 0.5


def test_too_little_rotation_is_refused() -> None:
    with pytest.raises(RegistrationInputError, match="turned only"):
        pivot_calibration(_poses(np.random.default_rng(42), 30, 5.0))


def test_a_slipping_tip_fails() -> None:
    poses = _poses(np.random.default_rng(43), 40, 30.0, noise_mm=0.2)
    poses[20:, :3, 3] += [4.0, 0.0, 0.0]  # the tip slid 4 mm out of the divot half way through
    result = pivot_calibration(poses)
    assert result.status == "failed"
    assert "RMSE" in result.warnings[0]


@pytest.mark.parametrize(
    ("poses", "message"),
    [
        (np.tile(np.eye(4), (3, 1, 1)), "at least 4 poses"),
        (np.zeros((5, 3, 3)), "(K, 4, 4)"),
        (np.tile(np.eye(4), (5, 1, 1)) * np.array([1, 1, 1, np.nan]), "NaN"),
        (np.tile(np.diag([2.0, 1.0, 1.0, 1.0]), (5, 1, 1)), "rotation"),
    ],
)
def test_bad_poses_are_refused(poses: np.ndarray, message: str) -> None:
    with pytest.raises(RegistrationInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        pivot_calibration(poses)
