"""SlicerIGT's registration pipeline rebuilt with VTK, as its modules configure it.

Fiducial Registration Wizard: vtkLandmarkTransform (RigidBody) from the measured to the planned landmarks.
Fiducials-to-Model Registration: the landmark-aligned surface points as vertices, vtkIterativeClosestPointTransform
onto the model polydata with MaximumNumberOfIterations = 100 and VTK defaults otherwise (a vtkCellLocator built
on every run, no mean-distance check, RMS mode, no centroid matching); the two results composed. Its Apply button
then shows the mean distance of the points to the model (``ComputeMeanDistance``: a second vtkCellLocator with one
cell per bucket, then FindClosestPoint per point); ``slicerigt_apply`` is the whole of that.
"""

from __future__ import annotations

import math

import numpy as np
import vtk
from numpy.typing import NDArray
from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

FloatArray = NDArray[np.float64]


def model_polydata(vertices: FloatArray, triangles: NDArray[np.int64]) -> vtk.vtkPolyData:
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(vertices), deep=True))
    cells = np.hstack([np.full((triangles.shape[0], 1), 3), triangles]).astype(np.int64).ravel()
    polys = vtk.vtkCellArray()
    polys.SetCells(triangles.shape[0], numpy_to_vtkIdTypeArray(cells, deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(points)
    poly.SetPolys(polys)
    return poly


def _vtk_points(array: FloatArray) -> vtk.vtkPoints:
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(array, dtype=np.float64), deep=True))
    return points


def _matrix(transform: vtk.vtkLinearTransform) -> FloatArray:
    m = transform.GetMatrix()
    return np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])


def landmark_registration(measured: FloatArray, planned: FloatArray) -> FloatArray:
    transform = vtk.vtkLandmarkTransform()
    transform.SetSourceLandmarks(_vtk_points(measured))
    transform.SetTargetLandmarks(_vtk_points(planned))
    transform.SetModeToRigidBody()
    transform.Update()
    return _matrix(transform)


def slicerigt_register(
    model: vtk.vtkPolyData,
    surface: FloatArray,
    measured: FloatArray,
    planned: FloatArray,
    iterations: int = 100,
) -> FloatArray:
    """Reference -> model matrix from the landmark step followed by VTK ICP (as SlicerIGT runs them)."""
    landmark = landmark_registration(measured, planned)
    aligned = surface @ landmark[:3, :3].T + landmark[:3, 3]
    cloud = vtk.vtkPolyData()
    cloud.SetPoints(_vtk_points(aligned))
    glyphs = vtk.vtkVertexGlyphFilter()
    glyphs.SetInputData(cloud)
    glyphs.Update()
    icp = vtk.vtkIterativeClosestPointTransform()
    icp.SetSource(glyphs.GetOutput())
    icp.SetTarget(model)
    icp.GetLandmarkTransform().SetModeToRigidBody()
    icp.SetMaximumNumberOfIterations(iterations)
    icp.Modified()
    icp.Update()
    return _matrix(icp) @ landmark


def mean_distance(model: vtk.vtkPolyData, points: FloatArray) -> float:
    """SlicerIGT's ComputeMeanDistance: mean distance of the (registered) points to the model's cells."""
    locator = vtk.vtkCellLocator()
    locator.SetDataSet(model)
    locator.SetNumberOfCellsPerBucket(1)
    locator.BuildLocator()
    closest = [0.0, 0.0, 0.0]
    cell, sub, squared = vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
    total = 0.0
    for point in points:
        locator.FindClosestPoint([float(x) for x in point], closest, cell, sub, squared)
        total += math.sqrt(float(squared))
    return total / len(points)


def slicerigt_apply(
    model: vtk.vtkPolyData, surface: FloatArray, measured: FloatArray, planned: FloatArray
) -> tuple[FloatArray, float]:
    """What the modules' Apply buttons run: the registration, then the mean distance it reports."""
    matrix = slicerigt_register(model, surface, measured, planned)
    return matrix, mean_distance(model, surface @ matrix[:3, :3].T + matrix[:3, 3])
