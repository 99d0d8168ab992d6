"""Fixtures for the file-format tests: the bundled femur as VTK polydata with its raw file coordinates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import vtk
from vtk.util.numpy_support import vtk_to_numpy

import registration_service

FEMUR = Path(registration_service.__file__).parent / "data" / "ProximalFemur.ply"


def polydata_arrays(pd: vtk.vtkPolyData) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a triangle-only polydata."""
    points = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64)
    polys = pd.GetPolys()
    offsets = vtk_to_numpy(polys.GetOffsetsArray())
    conn = vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    assert np.all(np.diff(offsets) == 3)
    return points, conn.reshape(-1, 3)


@pytest.fixture(scope="session")
def femur_polydata() -> vtk.vtkPolyData:
    reader = vtk.vtkPLYReader()
    reader.SetFileName(str(FEMUR))
    reader.Update()
    pd = vtk.vtkPolyData()
    pd.DeepCopy(reader.GetOutput())
    assert pd.GetNumberOfPoints() == 1567 and pd.GetNumberOfCells() == 3130
    return pd


@pytest.fixture(scope="session")
def femur_corners(femur_polydata: vtk.vtkPolyData) -> np.ndarray:
    """(M, 3, 3) triangle corners in the file's own coordinates, as VTK reads them."""
    vertices, triangles = polydata_arrays(femur_polydata)
    return vertices[triangles]
