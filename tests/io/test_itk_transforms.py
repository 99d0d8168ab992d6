"""ITK transform files: what we write SimpleITK reads as Slicer would, what SimpleITK writes we read."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from registration_service.io.transforms import TransformFormatError, read_itk_transform, write_itk_transform

FLIP = np.array([-1.0, -1.0, 1.0])  # RAS <-> LPS


def reference_to_ras(seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.uniform(-150, 150, 3)
    return m


def apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


@pytest.mark.parametrize("suffix", [".h5", ".tfm", ".txt"])
def test_written_file_moves_reference_points_into_ras_as_slicer_reads_it(tmp_path: Path, suffix: str) -> None:
    m = reference_to_ras()
    path = tmp_path / f"ReferenceToRas{suffix}"
    write_itk_transform(path, m)
    itk = sitk.ReadTransform(str(path))
    rng = np.random.default_rng(0)
    for p_ref in rng.uniform(-100, 100, (5, 3)):
        p_ras = apply(m, p_ref)
        # ITK's transform is the resampling one, in LPS: it maps the RAS (fixed) point, expressed in LPS,
        # to the Reference (moving) point, expressed in LPS.
        back_lps = np.array(itk.TransformPoint(tuple(p_ras * FLIP)))
        np.testing.assert_allclose(back_lps * FLIP, p_ref, atol=1e-9)
    np.testing.assert_allclose(read_itk_transform(path), m, atol=1e-12)


def test_h5_has_itk_layout(tmp_path: Path) -> None:
    path = tmp_path / "t.h5"
    write_itk_transform(path, reference_to_ras())
    with h5py.File(path, "r") as f:
        g = f["TransformGroup/0"]
        assert g["TransformType"][0] == b"AffineTransform_double_3_3"
        assert (
            h5py.check_string_dtype(g["TransformType"].dtype).length is None
        )  # variable-length, as ITK writes
        assert g["TransformParameters"].shape == (12,) and g["TransformParameters"].dtype == np.float64
        np.testing.assert_array_equal(g["TransformFixedParameters"][()], [0, 0, 0])
        assert {"ITKVersion", "HDFVersion", "OSName", "OSVersion"} <= set(f.keys())


def test_known_file_as_slicer_writes_a_translation(tmp_path: Path) -> None:
    # Slicer saves a ReferenceToRas that shifts points by (10, 20, 30) mm in RAS as the LPS inverse:
    # a shift of (-10, -20, -30) RAS = (10, 20, -30) LPS.
    path = tmp_path / "shift.tfm"
    path.write_text(
        "#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
        "Parameters: 1 0 0 0 1 0 0 0 1 10 20 -30\nFixedParameters: 0 0 0\n"
    )
    expected = np.eye(4)
    expected[:3, 3] = [10, 20, 30]
    np.testing.assert_allclose(read_itk_transform(path), expected)
    write_itk_transform(tmp_path / "ours.tfm", expected)
    params = (tmp_path / "ours.tfm").read_text().splitlines()[3].split(":")[1].split()
    np.testing.assert_allclose(
        [float(v) for v in params], [1, 0, 0, 0, 1, 0, 0, 0, 1, 10, 20, -30], atol=1e-12
    )


def _check_read_matches_sitk(path: Path, itk: sitk.Transform) -> None:
    m = read_itk_transform(path)
    rng = np.random.default_rng(1)
    for x_lps in rng.uniform(-100, 100, (5, 3)):
        # read_itk_transform returns ReferenceToRas = inverse of the stored (LPS, resampling) transform.
        y_lps = np.array(itk.TransformPoint(tuple(x_lps)))
        np.testing.assert_allclose(apply(m, y_lps * FLIP), x_lps * FLIP, atol=1e-8)


def _euler(zyx: bool) -> sitk.Transform:
    t = sitk.Euler3DTransform()
    t.SetRotation(0.1, -0.4, 0.7)
    t.SetTranslation((5.0, -3.0, 12.0))
    t.SetCenter((10.0, 20.0, -5.0))
    t.SetComputeZYX(zyx)
    return t


def _versor() -> sitk.Transform:
    t = sitk.VersorRigid3DTransform()
    t.SetRotation((0.3, -0.2, 0.5), 0.8)
    t.SetTranslation((1.0, 2.0, 3.0))
    t.SetCenter((-4.0, 5.0, 6.0))
    return t


def _affine() -> sitk.Transform:
    t = sitk.AffineTransform(3)
    t.SetMatrix(Rotation.from_euler("xyz", [20, -10, 35], degrees=True).as_matrix().ravel().tolist())
    t.SetTranslation((7.0, 8.0, -9.0))
    t.SetCenter((1.0, -2.0, 3.0))
    return t


def _composite() -> sitk.Transform:
    c = sitk.CompositeTransform(3)
    c.AddTransform(_euler(False))
    c.AddTransform(_versor())
    return c


@pytest.mark.parametrize("make", [_affine, lambda: _euler(False), lambda: _euler(True), _versor, _composite])
@pytest.mark.parametrize("suffix", [".h5", ".tfm"])
def test_files_written_by_simpleitk_are_read(tmp_path: Path, make, suffix: str) -> None:  # type: ignore[no-untyped-def]
    itk = make()
    path = tmp_path / f"t{suffix}"
    sitk.WriteTransform(itk, str(path))
    _check_read_matches_sitk(path, itk)


@pytest.mark.parametrize(
    ("matrix", "reason"),
    [
        (np.zeros((3, 3)), "4x4"),
        (np.diag([1.0, 1.0, np.nan, 1.0]), "NaN"),
        (np.diag([1.0, 1.0, 0.0, 1.0]), "singular"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "last row"),
    ],
)
def test_bad_matrices_are_refused_and_nothing_is_written(
    tmp_path: Path, matrix: np.ndarray, reason: str
) -> None:
    with pytest.raises(TransformFormatError, match=reason):
        write_itk_transform(tmp_path / "t.h5", matrix)
    assert list(tmp_path.iterdir()) == []


def test_bad_transform_files(tmp_path: Path) -> None:
    with pytest.raises(TransformFormatError, match="not found"):
        read_itk_transform(tmp_path / "absent.h5")
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not hdf5 at all")
    with pytest.raises(TransformFormatError, match="garbage.h5"):
        read_itk_transform(garbage)
    text = tmp_path / "empty.tfm"
    text.write_text("#Insight Transform File V1.0\n")
    with pytest.raises(TransformFormatError, match="no 'Transform:'"):
        read_itk_transform(text)
    bspline = tmp_path / "b.tfm"
    bspline.write_text("#Insight Transform File V1.0\n#Transform 0\nTransform: BSplineTransform_double_3_3\n")
    with pytest.raises(TransformFormatError, match="unsupported transform type"):
        read_itk_transform(bspline)
    short = tmp_path / "short.tfm"
    short.write_text("Transform: AffineTransform_double_3_3\nParameters: 1 0 0\nFixedParameters: 0 0 0\n")
    with pytest.raises(TransformFormatError, match="needs 12 parameters"):
        read_itk_transform(short)
    with pytest.raises(TransformFormatError, match="unknown transform format"):
        write_itk_transform(tmp_path / "t.mat", np.eye(4))
