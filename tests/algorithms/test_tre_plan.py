"""Expected TRE (Fitzpatrick and covariance forms) and the plan check."""

from __future__ import annotations

import numpy as np
import pytest

from registration_service.algorithms import (
    PreparedModel,
    RegistrationInputError,
    check_plan,
    expected_tre,
    register_paired_points,
    tre_from_covariance,
)

from .simulation import LANDMARKS, apply, random_pose, to_frame


def test_fitzpatrick_formula_matches_monte_carlo() -> None:
    rng = np.random.default_rng(30)
    fiducials = np.array([[40.0, 4.0, -4.0], [-39.0, -15.0, -39.0], [-7.0, 5.0, 50.0], [-13.0, 4.0, 4.0]])
    targets = np.array([[0.0, 0.0, 0.0], [30.0, 20.0, 10.0], [-60.0, 0.0, 40.0]])
    fle = 1.5
    squared = []
    for _ in range(3000):
        true = random_pose(rng)
        noisy = fiducials + rng.normal(scale=fle / np.sqrt(3), size=fiducials.shape)
        result = register_paired_points(to_frame(true, noisy), fiducials)
        squared.append(np.sum((apply(result.matrix, to_frame(true, targets)) - targets) ** 2, axis=1))
    measured = np.sqrt(np.mean(squared, axis=0))
    # The formula is first order in FLE/fiducial spread; 3000 trials estimate an RMS to about ±2.6%.
    np.testing.assert_allclose(expected_tre(fiducials, targets, fle), measured, rtol=0.1)


def test_covariance_form_at_the_centre_is_the_translation_variance() -> None:
    rng = np.random.default_rng(31)
    a = rng.normal(size=(6, 6))
    covariance = a @ a.T
    centre = np.array([1.0, 2.0, 3.0])
    at_centre = tre_from_covariance(covariance, centre, centre[None, :])[0]
    assert at_centre == pytest.approx(np.sqrt(np.trace(covariance[3:, 3:])))
    rotation_only = np.zeros((6, 6))
    rotation_only[0, 0] = 1e-4  # 0.01 rad RMS about x
    far = tre_from_covariance(rotation_only, np.zeros(3), np.array([[0.0, 100.0, 0.0], [50.0, 0.0, 0.0]]))
    np.testing.assert_allclose(far, [1.0, 0.0], atol=1e-12)


def test_a_well_spread_plan_passes(femur: PreparedModel) -> None:
    plan = check_plan(femur, LANDMARKS, fle_mm=1.5)
    assert plan.status == "ok"
    assert plan.warnings == ()
    assert 0.3 < plan.expected_tre_mm < 1.5
    assert plan.expected_tre_max_mm >= plan.expected_tre_mm
    assert np.linalg.norm(plan.weakest_direction) == pytest.approx(1.0)


def test_nearly_collinear_plan_fails_with_a_warning(femur: PreparedModel) -> None:
    line = np.array([[0.0, 0.0, -40.0], [0.5, 0.0, -10.0], [0.0, 0.8, 20.0], [0.0, 0.0, 50.0]])
    plan = check_plan(femur, line, fle_mm=1.5)
    assert plan.status == "failed"
    assert any("collinear" in w for w in plan.warnings)
    assert abs(plan.weakest_direction[2]) < 0.2  # the weak direction is across the line, not along it


def test_clustered_plan_warns(femur: PreparedModel) -> None:
    cluster = LANDMARKS[0] + np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 6.0, 0.0], [0.0, 0.0, 6.0]])
    plan = check_plan(femur, cluster, fle_mm=1.5)
    assert any("clustered" in w for w in plan.warnings)
    assert any("from the landmarks' centre" in w for w in plan.warnings)
    assert plan.status == "failed"  # a 6 mm cluster cannot hold a target 40 mm away within 2 mm
    assert plan.expected_tre_mm > check_plan(femur, LANDMARKS, fle_mm=1.5).expected_tre_mm * 3


def test_far_target_warns(femur: PreparedModel) -> None:
    plan = check_plan(femur, LANDMARKS, fle_mm=1.5, targets=[[0.0, 0.0, 300.0]])
    assert any("target 1" in w for w in plan.warnings)
    assert plan.expected_tre_per_target_mm is not None and plan.expected_tre_per_target_mm.shape == (1,)


@pytest.mark.parametrize(
    ("points", "fle", "message"),
    [
        (LANDMARKS[:2], 1.5, "at least 3"),
        ([[0, 0, 0], [0, 0, 10], [0, 0, 20]], 1.5, "collinear"),
        (LANDMARKS, 0.0, "fle_mm"),
        (np.vstack([LANDMARKS[:3], [np.nan, 0, 0]]), 1.5, "NaN"),
    ],
)
def test_unusable_plans_are_refused(femur: PreparedModel, points, fle: float, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(RegistrationInputError, match=message):
        check_plan(femur, points, fle_mm=fle)
