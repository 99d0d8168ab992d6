"""ITK transform files (.h5, .tfm/.txt) holding a rigid ``ReferenceToRas`` the way 3D Slicer loads it.

ITK files are in LPS and in the resampling direction: the stored transform maps points of the fixed space
(Slicer's parent, here RAS) into the moving space (here Reference), i.e. the inverse of the transform that
moves points. With ``F = diag(-1, -1, 1, 1)`` (RAS <-> LPS):

    stored = F @ inv(ReferenceToRas) @ F          ReferenceToRas = inv(F @ stored @ F)

(Slicer developer guide, "Transforms"; design.md "Coordinate systems".)

Written: ``AffineTransform_double_3_3`` with the 9 matrix entries row by row, then the translation, and a
zero centre as fixed parameters; .h5 in the layout ITK's HDF5TransformIO writes (``/TransformGroup/0/
TransformType``, ``TransformParameters``, ``TransformFixedParameters`` plus the version strings).
Read: the same, plus ``MatrixOffsetTransformBase``, ``Euler3DTransform``, ``VersorRigid3DTransform``,
``Similarity3DTransform``, ``TranslationTransform`` and composites of them (float or double).
"""

from __future__ import annotations

import io
import logging
import platform
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from registration_service.io.atomic import atomic_write_bytes, atomic_write_text

logger = logging.getLogger(__name__)

Matrix = npt.NDArray[np.float64]
_F = np.diag([-1.0, -1.0, 1.0, 1.0])


class TransformFormatError(ValueError):
    """A transform file or matrix that cannot be used; the message says why."""


def _validated(matrix: npt.ArrayLike) -> Matrix:
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise TransformFormatError(f"transform must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise TransformFormatError("transform contains NaN or infinity")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise TransformFormatError(f"transform's last row must be 0 0 0 1, got {m[3].tolist()}")
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise TransformFormatError("transform is singular (cannot be inverted)")
    return m


def ras_to_itk_parameters(reference_to_ras: npt.ArrayLike) -> tuple[list[float], list[float]]:
    """(Parameters, FixedParameters) of the ITK affine transform for this ``ReferenceToRas``."""
    stored = _F @ np.linalg.inv(_validated(reference_to_ras)) @ _F
    return [*stored[:3, :3].ravel().tolist(), *stored[:3, 3].tolist()], [0.0, 0.0, 0.0]


def write_itk_transform(path: str | Path, reference_to_ras: npt.ArrayLike) -> None:
    """Write ``reference_to_ras`` as an ITK transform file (.h5, .tfm or .txt) that Slicer loads as is."""
    p = Path(path)
    params, fixed = ras_to_itk_parameters(reference_to_ras)
    suffix = p.suffix.lower()
    if suffix in (".tfm", ".txt"):
        text = (
            "#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
            f"Parameters: {' '.join(repr(v) for v in params)}\n"
            f"FixedParameters: {' '.join(repr(v) for v in fixed)}\n"
        )
        atomic_write_text(p, text)
    elif suffix in (".h5", ".hdf5"):
        atomic_write_bytes(p, _h5_bytes("AffineTransform_double_3_3", params, fixed))
    else:
        raise TransformFormatError(f"{p}: unknown transform format {p.suffix!r}; expected .h5, .tfm or .txt")
    logger.debug("wrote %s", p)


def _h5_bytes(kind: str, params: Sequence[float], fixed: Sequence[float]) -> bytes:
    import h5py

    vlen = h5py.string_dtype("ascii")
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        for name, value in (
            ("HDFVersion", f"HDF5 library version: {h5py.version.hdf5_version}"),
            ("ITKVersion", "5.4.0"),
            ("OSName", platform.system()),
            ("OSVersion", platform.release()),
        ):
            f.create_dataset(name, data=np.array([value.encode()], dtype=object), dtype=vlen)
        group = f.create_group("TransformGroup").create_group("0")
        group.create_dataset("TransformType", data=np.array([kind.encode()], dtype=object), dtype=vlen)
        group.create_dataset("TransformParameters", data=np.asarray(params, dtype="<f8"))
        group.create_dataset("TransformFixedParameters", data=np.asarray(fixed, dtype="<f8"))
    return buf.getvalue()


def read_itk_transform(path: str | Path) -> Matrix:
    """Read an ITK transform file and return the ``ReferenceToRas`` (RAS, point-moving) 4x4 it stands for."""
    p = Path(path)
    if not p.exists():
        raise TransformFormatError(f"{p}: file not found")
    suffix = p.suffix.lower()
    try:
        if suffix in (".h5", ".hdf5"):
            items = _read_h5(p)
        elif suffix in (".tfm", ".txt"):
            items = _read_tfm(p.read_text(encoding="ascii", errors="replace"))
        else:
            raise TransformFormatError(f"unknown transform format {p.suffix!r}; expected .h5, .tfm or .txt")
        stored = _compose(items)
    except TransformFormatError as err:
        raise TransformFormatError(f"{p}: {err}") from None
    except (OSError, KeyError, ValueError) as err:
        raise TransformFormatError(f"{p}: malformed transform file ({err})") from err
    return np.asarray(np.linalg.inv(_F @ stored @ _F), dtype=np.float64)


TransformItem = tuple[str, list[float], list[float]]


def _read_tfm(text: str) -> list[TransformItem]:
    kinds: list[str] = []
    params: list[list[float]] = []
    fixed: list[list[float]] = []
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip()
        if key == "Transform":
            kinds.append(value.strip())
            params.append([])
            fixed.append([])
        elif key == "Parameters" and kinds:
            params[-1] = [float(v) for v in value.split()]
        elif key == "FixedParameters" and kinds:
            fixed[-1] = [float(v) for v in value.split()]
    if not kinds:
        raise TransformFormatError("no 'Transform:' entry (not an ITK transform file)")
    return list(zip(kinds, params, fixed, strict=True))


def _read_h5(p: Path) -> list[TransformItem]:
    import h5py

    with h5py.File(p, "r") as f:
        if "TransformGroup" not in f:
            raise TransformFormatError("no /TransformGroup (not an ITK HDF5 transform)")
        group = f["TransformGroup"]
        items = []
        for name in sorted(group.keys(), key=int):
            g = group[name]
            kind = g["TransformType"][()]
            kind = kind[0] if isinstance(kind, np.ndarray) else kind
            kind = kind.decode() if isinstance(kind, bytes) else str(kind)
            params = g["TransformParameters"][()].tolist() if "TransformParameters" in g else []
            fixed = g["TransformFixedParameters"][()].tolist() if "TransformFixedParameters" in g else []
            items.append((kind, params, fixed))
    return items


def _compose(items: list[TransformItem]) -> Matrix:
    if items[0][0].startswith("CompositeTransform"):
        items = items[1:]
        if not items:
            raise TransformFormatError("composite transform holds no transforms")
    # A composite applies its queue back to front: T(x) = T0(T1(...Tn(x))).
    total = np.eye(4)
    for kind, params, fixed in items:
        total = total @ _item_matrix(kind, params, fixed)
    return total


def _item_matrix(kind: str, params: list[float], fixed: list[float]) -> Matrix:
    base = kind.split("_")[0]
    center = np.asarray(fixed[:3] if len(fixed) >= 3 else [0.0, 0.0, 0.0], dtype=np.float64)
    if base in ("AffineTransform", "MatrixOffsetTransformBase"):
        _need(kind, params, 12)
        rot = np.asarray(params[:9]).reshape(3, 3)
        trans = np.asarray(params[9:12])
    elif base == "Euler3DTransform":
        _need(kind, params, 6)
        rot = _euler(*params[:3], zyx=len(fixed) > 3 and fixed[3] != 0)
        trans = np.asarray(params[3:6])
    elif base in ("VersorRigid3DTransform", "Similarity3DTransform", "ScaleVersor3DTransform"):
        _need(kind, params, 6)
        rot = _versor(*params[:3])
        trans = np.asarray(params[3:6])
        if base == "Similarity3DTransform":
            _need(kind, params, 7)
            rot = rot * params[6]
    elif base == "TranslationTransform":
        _need(kind, params, 3)
        rot = np.eye(3)
        trans = np.asarray(params[:3])
        center = np.zeros(3)
    else:
        raise TransformFormatError(f"unsupported transform type {kind!r}")
    m = np.eye(4)
    m[:3, :3] = rot
    # ITK: y = R (x - c) + c + t
    m[:3, 3] = trans + center - rot @ center
    if not np.all(np.isfinite(m)):
        raise TransformFormatError(f"{kind} parameters are not finite")
    return m


def _need(kind: str, params: list[float], n: int) -> None:
    if len(params) < n:
        raise TransformFormatError(f"{kind} needs {n} parameters, the file has {len(params)}")


def _euler(ax: float, ay: float, az: float, *, zyx: bool) -> npt.NDArray[np.float64]:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    # itk::Euler3DTransform: Z*X*Y by default, Z*Y*X when ComputeZYX is set.
    return np.asarray(rz @ ry @ rx if zyx else rz @ rx @ ry, dtype=np.float64)


def _versor(x: float, y: float, z: float) -> npt.NDArray[np.float64]:
    w = np.sqrt(max(0.0, 1.0 - (x * x + y * y + z * z)))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
