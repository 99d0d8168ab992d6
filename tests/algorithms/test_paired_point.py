"""Paired-point registration: exact recovery, the reflection fix, weights, FRE statistics, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from registration_service.algorithms import RegistrationInputError, register_paired_points

from .simulation import apply, random_pose, to_frame


@pytest.mark.parametrize("count", [3, 4, 7, 25])
def test_exact_recovery_without_noise(count: int) -> None:
    rng = np.random.default_rng(count)
    for _ in range(10):
        true = random_pose(rng)
        planned = rng.uniform(-60, 60, size=(count, 3))
        result = register_paired_points(to_frame(true, planned), planned)
        np.testing.assert_allclose(result.matrix, true, atol=1e-9)
        assert result.fre_rms_mm < 1e-9
        assert result.residuals_mm.shape == (count,)
        assert result.status == "ok"


def test_reflection_is_never_returned() -> None:
    # Planned points are a mirror image of the measured ones: the best orthogonal map is a reflection (det -1);
    # the rigid answer must be a proper rotation with a correspondingly larger FRE.
    rng = np.random.default_rng(3)
    measured = rng.uniform(-50, 50, size=(6, 3))
    planned = measured * np.array([-1.0, 1.0, 1.0])
    result = register_paired_points(measured, planned)
    rotation = result.matrix[:3, :3]
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert result.fre_rms_mm > 1.0


def test_nearly_planar_noisy_points_stay_proper_rotations() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        true = random_pose(rng)
        planned = np.column_stack([rng.uniform(-40, 40, size=(4, 2)), rng.normal(scale=0.05, size=4)])
        measured = to_frame(true, planned + rng.normal(scale=1.0, size=planned.shape))
        assert np.linalg.det(register_paired_points(measured, planned).matrix[:3, :3]) == pytest.approx(1.0)


def test_zero_weight_ignores_a_wrong_point_and_weights_change_the_fit() -> None:
    rng = np.random.default_rng(5)
    true = random_pose(rng)
    planned = rng.uniform(-50, 50, size=(6, 3))
    measured = to_frame(true, planned)
    measured[2] += [15.0, -4.0, 8.0]
    weights = np.ones(6)
    weights[2] = 0.0
    ignored = register_paired_points(measured, planned, weights)
    np.testing.assert_allclose(ignored.matrix, true, atol=1e-9)
    assert ignored.residuals_mm[2] > 10.0
    unweighted = register_paired_points(measured, planned)
    assert np.abs(unweighted.matrix - true).max() > 0.1
    weights[2] = 0.5
    half = register_paired_points(measured, planned, weights)
    assert 0 < np.abs(half.matrix - true).max() < np.abs(unweighted.matrix - true).max()


def test_fre_matches_fitzpatrick_expectation() -> None:
    # E[FRE²] = FLE² (1 - 2/N) for isotropic noise (Fitzpatrick 1998, eq. 10).
    rng = np.random.default_rng(6)
    fle, count = 1.5, 6
    planned = rng.uniform(-50, 50, size=(count, 3))
    squares = []
    for _ in range(2000):
        true = random_pose(rng)
        noisy = planned + rng.normal(scale=fle / np.sqrt(3), size=planned.shape)
        result = register_paired_points(to_frame(true, noisy), planned, fle_mm=fle)
        squares.append(result.fre_rms_mm**2)
    expected = fle**2 * (1 - 2 / count)
    assert np.mean(squares) == pytest.approx(expected, rel=0.08)
    assert result.expected_fre_mm == pytest.approx(np.sqrt(expected))


def test_swapped_landmarks_fail_and_name_a_point() -> None:
    rng = np.random.default_rng(7)
    true = random_pose(rng)
    planned = np.array([[40.0, 4.0, -4.0], [-39.0, -15.0, -39.0], [-7.0, 5.0, 50.0], [-13.0, 4.0, 4.0]])
    measured = to_frame(true, planned + rng.normal(scale=0.5, size=planned.shape))
    measured[[1, 2]] = measured[[2, 1]]
    result = register_paired_points(measured, planned, fle_mm=1.5)
    assert result.status == "failed"
    assert "point" in result.warnings[0] and "FRE" in result.warnings[0]
    good = register_paired_points(measured[[0, 2, 1, 3]], planned, fle_mm=1.5)
    assert good.status == "ok"
    assert np.linalg.norm(apply(good.matrix, measured[[0, 2, 1, 3]]) - planned, axis=1).max() < 2.0


@pytest.mark.parametrize(
    ("measured", "planned", "weights", "message"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), None, "at least 3"),
        (np.eye(3), np.eye(4)[:, :3], None, "3 measured points but 4 planned"),
        ([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], np.eye(3), None, "NaN or infinity"),
        ([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]], np.eye(3), None, "NaN or infinity"),
        ([[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]], np.eye(4)[:, :3] * 10, None, "collinear"),
        (
            [[0, 0, 0], [0, 0, 0], [0, 10, 0], [10, 0, 0]],
            np.eye(4)[:, :3] * 10,
            None,
            "points 1 and 2 coincide",
        ),
        (np.eye(3) * 10, np.eye(3) * 10, [1.0, -1.0, 1.0], "non-negative"),
        (np.eye(3) * 10, np.eye(3) * 10, [1.0, 1.0], "2 weights given for 3"),
        (np.eye(4)[:, :3] * 10, np.eye(4)[:, :3] * 10, [1.0, 1.0, 0.0, 0.0], "positive weight"),
        (np.zeros((3, 2)), np.zeros((3, 2)), None, "(N, 3)"),
        ("abc", np.eye(3), None, "not numeric"),
    ],
)
def test_degenerate_input_is_refused_with_a_reason(measured, planned, weights, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(RegistrationInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        register_paired_points(measured, planned, weights)


def test_inputs_are_not_modified() -> None:
    rng = np.random.default_rng(8)
    measured, planned = rng.normal(size=(5, 3)) * 30, rng.normal(size=(5, 3)) * 30
    before = measured.copy(), planned.copy()
    register_paired_points(measured, planned)
    np.testing.assert_array_equal(measured, before[0])
    np.testing.assert_array_equal(planned, before[1])
