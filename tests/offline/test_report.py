"""The report dict, its JSON/CSV/text forms, ground-truth TRE and the residual picture, on real results."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from registration_service.algorithms import prepare_model, register_paired_points, register_surface
from registration_service.report import (
    build_report,
    error_table,
    format_error_table,
    ground_truth_tre,
    make_provenance,
    report_json,
    write_error_table_csv,
    write_report,
)
from registration_service.residual_plot import write_residual_png

from .offline_case import Case, apply, sample_surface

CONTRACT_KEYS = {
    "landmark_registration",
    "surface_registration",
    "expected_tre_mm",
    "timing_ms",
    "warnings",
    "status",
}


@pytest.fixture
def results(case: Case):  # type: ignore[no-untyped-def]
    measured = case.measured_ref
    landmark = register_paired_points(measured, case.planned_ras, fle_mm=1.0)
    model = prepare_model(case.mesh.vertices, case.mesh.triangles)
    rng = np.random.default_rng(5)
    surface_ras = sample_surface(case.mesh, 80, rng)
    surface_ref = apply(np.linalg.inv(case.truth), surface_ras + rng.normal(0, 0.14, surface_ras.shape))
    surface_ref[3] += [8.0, -6.0, 5.0]  # one gross outlier
    surface = register_surface(model, surface_ref, measured, case.planned_ras, landmark_error_mm=1.0)
    return landmark, surface


def test_full_report_has_contract_keys_and_is_strict_json(case: Case, results) -> None:  # type: ignore[no-untyped-def]
    landmark, surface = results
    report = build_report(
        landmark=landmark,
        surface=surface,
        timing_ms={"model_preparation": 12.5, "landmark_registration": 0.4, "surface_registration": 30.0},
        warnings=["note"],
        provenance=make_provenance(
            files={"model": case.model}, counts={"surface_points": 80}, parameters={"x": 1}
        ),
        ground_truth={"matrix": case.truth, "targets": case.mesh.vertices},
        landmark_labels=[f"L{i + 1}" for i in range(6)],
        tracker_noise_mm=0.25,
    )
    assert set(report) >= CONTRACT_KEYS
    assert report["status"] == surface.status == "ok"
    lm, sr = report["landmark_registration"], report["surface_registration"]
    assert set(lm) >= {"matrix", "fre_rms_mm", "residuals_mm"}
    assert set(sr) >= {"matrix", "iterations", "converged", "surface_distance_mm", "residuals_mm"}
    assert set(sr["surface_distance_mm"]) == {"mean", "std", "rms", "max", "min"}
    assert 3 in sr["outlier_indices"]
    assert len(sr["weakest_direction"]) == 3 and sr["ambiguous"] is False
    assert np.array(report["reference_to_ras"]).shape == (4, 4)
    assert report["reference_to_ras"] == sr["matrix"]
    assert report["expected_tre_mm"] == pytest.approx(surface.expected_tre_mm)
    assert report["timing_ms"]["model_preparation"] == 12.5
    assert report["warnings"][0] == "note"
    assert report["ground_truth"]["tre_mm"]["max"] < 1.0
    assert report["provenance"]["versions"]["numpy"] == np.__version__
    assert len(report["provenance"]["files"]["model"]["sha256"]) == 64
    text = report_json(report)
    assert json.loads(text) == report
    assert "NaN" not in text and "Infinity" not in text


def test_landmark_only_report_and_failed_status(case: Case) -> None:
    landmark = register_paired_points(case.measured_ref, case.planned_ras, fle_mm=1.0)
    report = build_report(landmark=landmark)
    assert report["status"] == "ok" and report["surface_registration"] is None
    assert report["reference_to_ras"] == report["landmark_registration"]["matrix"]
    assert set(report["timing_ms"]) >= {"model_preparation", "landmark_registration", "surface_registration"}
    swapped = case.measured_ref.copy()
    swapped[[0, 1]] = swapped[[1, 0]]
    bad = register_paired_points(swapped, case.planned_ras, fle_mm=1.0)
    assert bad.status == "failed"
    failed = build_report(landmark=bad)
    assert failed["status"] == "failed"
    assert any(w.startswith("landmarks: ") for w in failed["warnings"])
    assert build_report()["status"] == "failed"
    with pytest.raises(ValueError, match="status"):
        build_report(landmark=landmark, status="great")


def test_non_finite_values_are_refused_and_nothing_is_written(tmp_path: Path, case: Case) -> None:
    landmark = register_paired_points(case.measured_ref, case.planned_ras)
    with pytest.raises(ValueError, match="expected_tre_mm"):
        build_report(landmark=landmark, expected_tre_mm=math.nan)
    folder = tmp_path / "out"
    folder.mkdir()
    path = folder / "report.json"
    write_report(path, build_report(landmark=landmark))
    before = path.read_bytes()
    with pytest.raises(ValueError, match="not finite"):
        write_report(path, {"status": "ok", "x": float("inf")})
    assert path.read_bytes() == before
    assert sorted(p.name for p in folder.iterdir()) == ["report.json"]


def test_ground_truth_tre_known_values() -> None:
    true = np.eye(4)
    est = np.eye(4)
    est[:3, 3] = [0.0, 3.0, 4.0]
    targets = np.array([[0.0, 0, 0], [100.0, 0, 0], [0, 0, 50.0]])
    assert ground_truth_tre(est, true, targets) == pytest.approx({"mean": 5.0, "rms": 5.0, "max": 5.0})
    # a 90 degree error about z through the origin: error = sqrt(2) * distance from the z axis
    rot = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    tre = ground_truth_tre(rot, true, targets)
    assert tre["max"] == pytest.approx(100 * math.sqrt(2)) and tre["mean"] == pytest.approx(
        100 * math.sqrt(2) / 3
    )
    moved = np.eye(4)
    moved[:3, 3] = [10, 20, 30]
    assert ground_truth_tre(moved, moved, targets)["max"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="no targets"):
        ground_truth_tre(est, true, np.zeros((0, 3)))


def test_error_table_csv_and_text(tmp_path: Path, results) -> None:  # type: ignore[no-untyped-def]
    landmark, surface = results
    report = build_report(landmark=landmark, surface=surface, landmark_labels=[f"L{i + 1}" for i in range(6)])
    path = tmp_path / "errors.csv"
    write_error_table_csv(path, report)
    summary_text, points_text = path.read_text().split("\n\n")
    summary = list(csv.DictReader(summary_text.splitlines()))
    names = [row["quantity"] for row in summary]
    assert names == ["landmark residual (paired-point)", "surface distance", "landmark residual (final)"]
    surf = summary[1]
    for key in ("mean", "std", "rms", "max", "min"):
        assert float(surf[f"{key}_mm"]) == pytest.approx(surface.surface_distance_mm[key], abs=1e-4)
    points = list(csv.DictReader(points_text.splitlines()))
    surface_rows = [r for r in points if r["group"] == "surface"]
    assert len(surface_rows) == 80
    assert {int(r["index"]) - 1 for r in surface_rows if r["outlier"] == "1"} == set(surface.outlier_indices)
    final = [r for r in points if r["group"] == "landmark"]
    assert [r["label"] for r in final] == [f"L{i + 1}" for i in range(6)]
    np.testing.assert_allclose(
        [float(r["residual_mm"]) for r in final], surface.landmark_residuals_mm, atol=1e-4
    )
    assert len([r for r in points if r["group"] == "landmark_paired_point"]) == 6
    text = format_error_table(report)
    assert "surface distance" in text and f"status: {report['status']}" in text
    assert len(error_table(report)) == 3


def test_residual_png(tmp_path: Path, results) -> None:  # type: ignore[no-untyped-def]
    landmark, surface = results
    report = build_report(landmark=landmark, surface=surface, tracker_noise_mm=0.25)
    path = tmp_path / "residuals.png"
    write_residual_png(path, report)
    image = matplotlib.image.imread(path)
    assert image.shape[0] >= 500 and image.shape[1] >= 800
    # red outlier crosses are drawn: some pixels are strongly red
    red = (image[..., 0] > 0.6) & (image[..., 1] < 0.3) & (image[..., 2] < 0.3)
    assert red.sum() > 20
    write_residual_png(tmp_path / "empty.png", build_report())
    assert (tmp_path / "empty.png").read_bytes()[:4] == b"\x89PNG"


def test_timing_keys(results) -> None:  # type: ignore[no-untyped-def]
    landmark, surface = results
    report = build_report(landmark=landmark, surface=surface)
    timing = report["timing_ms"]
    assert timing["surface_registration"] == pytest.approx(surface.timing_ms["total"])
    assert all(f"surface_{k}" in timing for k in surface.timing_ms)
    assert timing["model_preparation"] == 0.0
    measured = build_report(landmark=landmark, surface=surface, timing_ms={"surface_registration": 99.0})
    assert measured["timing_ms"]["surface_registration"] == 99.0
