"""The committed Slicer-style case (tests/data/femur_case) registers to its known transform."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from registration_service.io.points import load_points
from registration_service.io.transforms import read_itk_transform
from registration_service.offline import main

from .offline_case import FEMUR

DATA = Path(__file__).resolve().parents[1] / "data" / "femur_case"


def test_committed_case(tmp_path: Path) -> None:
    truth = read_itk_transform(DATA / "TrueReferenceToRas.tfm")
    expected = np.eye(4)
    expected[:3, :3] = Rotation.from_euler("zyx", [35, -20, 15], degrees=True).as_matrix()
    expected[:3, 3] = [120.0, -45.0, 310.0]
    np.testing.assert_allclose(truth, expected, atol=1e-9)
    assert len(load_points(DATA / "SurfacePoints.csv")) == 80
    out = tmp_path / "report.json"
    code = main(
        ["--model", str(FEMUR), "--planned", str(DATA / "PlannedLandmarks.mrk.json"),
         "--landmarks", str(DATA / "CollectedLandmarks.fcsv"), "--surface", str(DATA / "SurfacePoints.csv"),
         "--true-transform", str(DATA / "TrueReferenceToRas.tfm"), "--out", str(out),
         "--transform", str(tmp_path / "ReferenceToRas.tfm")]
    )  # fmt: skip
    assert code == 0
    report = json.loads(out.read_text())
    assert report["status"] == "ok"
    assert report["ground_truth"]["tre_mm"]["max"] < 1.0
    found = read_itk_transform(tmp_path / "ReferenceToRas.tfm")
    angle = np.degrees(Rotation.from_matrix(found[:3, :3].T @ truth[:3, :3]).magnitude())
    assert angle < 0.5 and np.linalg.norm(found[:3, 3] - truth[:3, 3]) < 5.0
