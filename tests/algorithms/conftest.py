"""Fixtures for the algorithm tests: the bundled femur, prepared once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from numpy.typing import NDArray

from registration_service.algorithms import PreparedModel, prepare_model

FloatArray = NDArray[np.float64]
FEMUR = Path(__file__).resolve().parents[2] / "registration_service" / "data" / "ProximalFemur.ply"


@pytest.fixture(scope="session")
def femur_mesh() -> tuple[FloatArray, NDArray[np.int64]]:
    mesh = o3d.io.read_triangle_mesh(str(FEMUR))
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


@pytest.fixture(scope="session")
def femur(femur_mesh: tuple[FloatArray, NDArray[np.int64]]) -> PreparedModel:
    return prepare_model(*femur_mesh)
