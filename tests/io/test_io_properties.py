"""Property tests: transforms and point lists survive a write/read round trip exactly (to float precision)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from registration_service.io.points import load_points, write_markups_json
from registration_service.io.transforms import read_itk_transform, write_itk_transform

finite = st.floats(min_value=-1000, max_value=1000, allow_nan=False, allow_infinity=False)


@st.composite
def rigid(draw: st.DrawFn) -> np.ndarray:
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(q).as_matrix()
    m[:3, 3] = [draw(finite) for _ in range(3)]
    return m


@settings(max_examples=40, deadline=None)
@given(matrix=rigid(), suffix=st.sampled_from([".h5", ".tfm", ".txt"]))
def test_transform_round_trip(matrix: np.ndarray, suffix: str) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"t{suffix}"
        write_itk_transform(path, matrix)
        np.testing.assert_allclose(read_itk_transform(path), matrix, atol=1e-9)


labels = st.text(st.characters(blacklist_categories=("Cs",)), min_size=1, max_size=12)


@settings(max_examples=40, deadline=None)
@given(
    points=st.lists(st.tuples(labels, finite, finite, finite), min_size=1, max_size=15),
    space=st.sampled_from(["LPS", "RAS"]),
)
def test_markups_round_trip(points: list[tuple[str, float, float, float]], space: str) -> None:
    names = [p[0] for p in points]
    xyz = np.array([p[1:] for p in points], dtype=np.float64)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "p.mrk.json"
        write_markups_json(path, names, xyz, coordinate_system=space)
        back = load_points(path)
    assert list(back.labels) == names
    np.testing.assert_array_equal(back.positions, xyz)
