"""Registration cases made from the bundled femur with a known ReferenceToRas, written as Slicer writes files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import vtk
from scipy.spatial.transform import Rotation

import registration_service
from registration_service.algorithms import prepare_model
from registration_service.io.mesh import TriangleMesh, load_mesh
from registration_service.io.points import write_markups_json

FEMUR = Path(registration_service.__file__).parent / "data" / "ProximalFemur.ply"
FLIP = np.array([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Case:
    folder: Path
    model: Path
    planned: Path
    landmarks: Path
    surface: Path
    truth: np.ndarray  # ReferenceToRas
    mesh: TriangleMesh
    planned_ras: np.ndarray
    measured_ref: np.ndarray


def apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def spread_landmarks(vertices: np.ndarray, count: int = 6) -> np.ndarray:
    """Farthest-point selection of model vertices (well spread, deterministic)."""
    chosen = [int(np.argmax(np.linalg.norm(vertices - vertices.mean(axis=0), axis=1)))]
    for _ in range(count - 1):
        d = np.min(np.linalg.norm(vertices[:, None, :] - vertices[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return vertices[chosen]


def sample_surface(mesh: TriangleMesh, count: int, rng: np.random.Generator) -> np.ndarray:
    tri = mesh.vertices[mesh.triangles]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # keep away from the flat cut of the shaft (lowest 15 % in z), which is not bone
    z = tri[:, :, 2].mean(axis=1)
    areas = np.where(z > np.quantile(z, 0.15), areas, 0.0)
    faces = rng.choice(len(tri), size=count, p=areas / areas.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[faces]
    return np.asarray(t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]))


def write_lps_stl(mesh: TriangleMesh, path: Path) -> None:
    """The model as Slicer saves it: LPS coordinates, 'SPACE=LPS' in the binary STL header."""
    pts = vtk.vtkPoints()
    for p in mesh.vertices * FLIP:
        pts.InsertNextPoint(*p)
    cells = vtk.vtkCellArray()
    for t in mesh.triangles:
        cells.InsertNextCell(3, [int(i) for i in t])
    pd = vtk.vtkPolyData()
    pd.SetPoints(pts)
    pd.SetPolys(cells)
    w = vtk.vtkSTLWriter()
    w.SetInputData(pd)
    w.SetFileName(str(path))
    w.SetFileTypeToBinary()
    w.SetHeader("3D Slicer output. SPACE=LPS")
    w.Write()


def write_csv(path: Path, labels: list[str] | None, points: np.ndarray) -> None:
    lines = ["label,x,y,z"] if labels else ["x,y,z"]
    for i, p in enumerate(points):
        cells = [f"{v:.6f}" for v in p]
        lines.append(",".join([labels[i], *cells]) if labels else ",".join(cells))
    path.write_text("\n".join(lines) + "\n")


def make_case(
    folder: Path, *, seed: int = 7, surface_count: int = 150, landmark_noise_mm: float = 0.8
) -> Case:
    rng = np.random.default_rng(seed)
    mesh = load_mesh(FEMUR)
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("zyx", [35, -20, 15], degrees=True).as_matrix()
    truth[:3, 3] = [120.0, -45.0, 310.0]
    to_ref = np.linalg.inv(truth)
    planned_ras = spread_landmarks(mesh.vertices, 6)
    labels = [f"L{i + 1}" for i in range(len(planned_ras))]
    # touched on the bone: misplaced along the surface by the landmark error, plus the tracker noise
    bone = prepare_model(mesh.vertices, mesh.triangles)
    _, normals = bone.smooth_normals(planned_ras)
    offset = rng.normal(0, landmark_noise_mm / np.sqrt(2), planned_ras.shape)
    offset -= (offset * normals).sum(axis=1, keepdims=True) * normals
    touched = bone.closest_points(planned_ras + offset)[0]
    measured_ref = apply(to_ref, touched + rng.normal(0, 0.25 / np.sqrt(3), planned_ras.shape))
    surface_ras = sample_surface(mesh, surface_count, rng)
    surface_ref = apply(to_ref, surface_ras + rng.normal(0, 0.25 / np.sqrt(3), surface_ras.shape))
    model = folder / "femur_lps.stl"
    write_lps_stl(mesh, model)
    planned = folder / "planned.mrk.json"
    write_markups_json(planned, labels, planned_ras, name="PlannedLandmarks", coordinate_system="LPS")
    landmarks = folder / "measured.csv"
    write_csv(landmarks, labels, measured_ref)
    surface = folder / "surface.csv"
    write_csv(surface, None, surface_ref)
    return Case(folder, model, planned, landmarks, surface, truth, mesh, planned_ras, measured_ref)
