"""Prepared model: mesh validation, exact distances, the error table, preparation time."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from registration_service.algorithms import (
    PreparedModel,
    RegistrationInputError,
    distance_stats,
    prepare_model,
    surface_distances,
)

from .conftest import FEMUR

CUBE_VERTICES = np.array([[x, y, z] for x in (0.0, 10.0) for y in (0.0, 10.0) for z in (0.0, 10.0)])
CUBE_TRIANGLES = np.array(
    [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
     [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
)  # fmt: skip


def test_femur_is_prepared_with_outward_unit_normals(femur: PreparedModel) -> None:
    assert femur.face_count == 3130
    np.testing.assert_allclose(np.linalg.norm(femur.face_normals, axis=1), 1.0, atol=1e-12)
    centres = femur.vertices[femur.triangles].mean(axis=1)
    outward = np.einsum("ij,ij->i", femur.face_normals, centres - femur.centroid) > 0
    assert outward.mean() > 0.9
    assert femur.face_areas.sum() == pytest.approx(
        np.linalg.norm(
            np.cross(
                femur.vertices[femur.triangles[:, 1]] - femur.vertices[femur.triangles[:, 0]],
                femur.vertices[femur.triangles[:, 2]] - femur.vertices[femur.triangles[:, 0]],
            ),
            axis=1,
        ).sum()
        / 2
    )
    with pytest.raises(ValueError):
        femur.vertices[0, 0] = 1.0


def test_vertices_are_on_the_surface_and_offsets_measure_exactly(femur: PreparedModel) -> None:
    assert surface_distances(femur, femur.vertices).max() < 1e-4
    cube = prepare_model(CUBE_VERTICES, CUBE_TRIANGLES)
    points = np.array(
        [[5.0, 5.0, 12.5], [5.0, -3.0, 5.0], [13.0, 14.0, 5.0], [-1.0, -2.0, -2.0], [5.0, 5.0, 9.0]]
    )
    expected = [2.5, 3.0, 5.0, 3.0, 1.0]
    np.testing.assert_allclose(surface_distances(cube, points), expected, atol=1e-5)


def test_distance_stats_is_the_error_table() -> None:
    stats = distance_stats([1.0, 2.0, 3.0, 6.0])
    assert stats == pytest.approx(
        {"mean": 3.0, "std": np.sqrt(3.5), "rms": np.sqrt(12.5), "max": 6.0, "min": 1.0}
    )
    with pytest.raises(RegistrationInputError, match="no distances"):
        distance_stats([])
    with pytest.raises(RegistrationInputError, match="NaN"):
        distance_stats([1.0, np.nan])


def test_degenerate_faces_are_dropped_and_counted() -> None:
    triangles = np.vstack([CUBE_TRIANGLES, [[0, 0, 1], [2, 2, 2]]])
    cube = prepare_model(CUBE_VERTICES, triangles)
    assert cube.face_count == 12 and cube.removed_faces == 2


@pytest.mark.parametrize(
    ("vertices", "triangles", "message"),
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int), "at least 3"),
        (CUBE_VERTICES, np.zeros((0, 3), dtype=int), "non-empty"),
        (np.vstack([CUBE_VERTICES[:7], [np.nan, 0, 0]]), CUBE_TRIANGLES, "NaN or infinity"),
        (CUBE_VERTICES, np.vstack([CUBE_TRIANGLES, [0, 1, 8]]), "outside 0..7"),
        (CUBE_VERTICES, np.vstack([CUBE_TRIANGLES, [0, -1, 2]]), "outside 0..7"),
        (CUBE_VERTICES, [[0, 1, 2], [3, 3, 3]], None),
        (np.zeros((4, 3)), [[0, 1, 2], [1, 2, 3]], "every face is degenerate"),
        (CUBE_VERTICES, CUBE_TRIANGLES[:, :2], "(M, 3)"),
        (CUBE_VERTICES, CUBE_TRIANGLES + 0.5, "integers"),
    ],
)
def test_broken_meshes_are_refused(vertices, triangles, message: str | None) -> None:  # type: ignore[no-untyped-def]
    if message is None:  # one good face among degenerate ones is still a usable (if poor) mesh
        assert prepare_model(vertices, triangles).face_count == 1
        return
    with pytest.raises(RegistrationInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        prepare_model(vertices, triangles)


def test_a_50k_face_model_is_prepared() -> None:
    mesh = o3d.io.read_triangle_mesh(str(FEMUR)).subdivide_loop(number_of_iterations=2)
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    assert triangles.shape[0] > 50_000
    model = prepare_model(vertices, triangles)  # its time is measured by the registration benchmark
    assert model.face_count == triangles.shape[0]
    assert model.vertex_normals.shape == vertices.shape


def test_smooth_normals_follow_a_sphere() -> None:
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=20.0, resolution=12)
    model = prepare_model(np.asarray(sphere.vertices), np.asarray(sphere.triangles))
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    on_surface = model.closest_points(20.0 * directions)[0]
    points = np.vstack([on_surface, model.vertices[:50]])  # points inside faces, and the mesh's own vertices
    distance, normals = model.smooth_normals(points)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert np.degrees(np.arccos(np.clip((normals * radial).sum(axis=1), -1, 1))).max() < 4.0
    assert distance.max() < 1e-4
    # Off the surface, the distance is exact and the normal is the one at the closest point.
    lifted_distance, lifted_normals = model.smooth_normals(on_surface + 2.0 * normals[:200])
    assert np.allclose(lifted_distance, 2.0, atol=0.3)
    assert np.allclose(lifted_normals, normals[:200], atol=0.1)
