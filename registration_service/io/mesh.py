"""Triangle surface models from STL, PLY, OBJ, legacy VTK and VTP files, returned in RAS mm.

Every rule here is the one 3D Slicer applies when it loads the same file (``vtkMRMLModelStorageNode::
ReadDataInternal``, Slicer 5), so the service uses exactly the surface Slicer shows:

- **Declared space.** Slicer writes ``SPACE=LPS`` (or ``SPACE=RAS``) into every model file it saves and reads
  it back from one place per format, matched exactly (case-sensitive, no spaces, ``SPACE=RAS`` tested first):
  the STL header (the ``solid`` line of an ASCII file, the 80-byte header of a binary one); each PLY
  ``comment`` line (not ``obj_info``); the OBJ header, i.e. the comment lines that open the file; the second
  (title) line of a legacy VTK file; the first value of the ``SPACE`` field-data string array of a VTP file
  (which contains ``RAS`` or ``LPS``). A ``SPACE`` field array in a legacy VTK file is not read by Slicer,
  and not here either.
- **Undeclared space.** A file that declares nothing is read as **LPS**, as Slicer reads a lone model file
  (``qSlicerModelsReader``: the storage node's default, with a warning "does not contain coordinate system
  information"). Only a scene written before Slicer 4.11 is read as RAS by Slicer; a lone file never is.
  ``load_mesh(..., assume_space="RAS")`` overrides that for a file known to hold RAS coordinates;
  ``TriangleMesh.space_declared`` tells which case applied.
- **OBJ length unit.** An OBJ header saying ``vertex coordinates are measured in units, where 1 unit = S mm``
  (Materialise Mimics / 3-matic) is scaled by S, as Slicer does. A unit other than mm, or a scale that is not
  positive, is loaded unscaled by Slicer with a warning; here it is refused, so the service never registers to
  a bone of the wrong size.

LPS -> RAS negates x and y, a rotation by 180 degrees about z, so triangle winding is unchanged.

:func:`write_ply` writes a RAS surface the other way: an ASCII PLY declaring ``SPACE=RAS`` (what the panel
serves to Slicer and navdemo hands to the simulator).
"""

from __future__ import annotations

import base64
import logging
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, cast

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

Space = Literal["RAS", "LPS"]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_OBJ_UNIT_KEY = "vertex coordinates are measured in units, where 1 unit ="
SUPPORTED_SUFFIXES = (".stl", ".ply", ".obj", ".vtk", ".vtp")


class MeshFormatError(ValueError):
    """A model file that cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class TriangleMesh:
    """A triangle surface in RAS mm. Arrays are read-only."""

    vertices: FloatArray
    triangles: IntArray
    source_space: Space
    space_declared: bool = True
    path: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        self.vertices.setflags(write=False)
        self.triangles.setflags(write=False)


def load_mesh(path: str | Path, *, assume_space: Space = "LPS") -> TriangleMesh:
    """Read a model file into a RAS triangle mesh as Slicer loads it; raise MeshFormatError naming the file and
    the fault. ``assume_space`` is the space of a file that declares none (Slicer's default: LPS)."""
    p = Path(path)
    if assume_space not in ("RAS", "LPS"):
        raise ValueError(f"assume_space must be 'RAS' or 'LPS', got {assume_space!r}")
    suffix = p.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshFormatError(
            f"{p}: unknown model format {suffix or '(no extension)'!r}; expected one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    try:
        data = p.read_bytes()
    except OSError as err:
        raise MeshFormatError(f"{p}: cannot read model file: {err.strerror or err}") from err
    if not data:
        raise MeshFormatError(f"{p}: file is empty")
    readers = {
        ".stl": _read_stl,
        ".ply": _read_ply,
        ".obj": _read_obj,
        ".vtk": _read_legacy_vtk,
        ".vtp": _read_vtp,
    }
    try:
        vertices, triangles, declared = readers[suffix](data)
    except MeshFormatError as err:
        raise MeshFormatError(f"{p}: {err}") from None
    except (ValueError, IndexError, struct.error, zlib.error, UnicodeDecodeError) as err:
        raise MeshFormatError(f"{p}: malformed {suffix[1:].upper()} file ({err})") from err
    return _finish(p, vertices, triangles, declared, assume_space)


def _finish(
    p: Path, vertices: FloatArray, triangles: IntArray, declared: Space | None, assume_space: Space
) -> TriangleMesh:
    vertices = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.ascontiguousarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshFormatError(f"{p}: no vertices")
    if len(triangles) == 0:
        raise MeshFormatError(f"{p}: no triangles (a surface model needs faces)")
    if not np.all(np.isfinite(vertices)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
        raise MeshFormatError(f"{p}: vertex {bad} is not finite (NaN or infinity)")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        bad_tri = int(
            np.flatnonzero((triangles < 0).any(axis=1) | (triangles >= len(vertices)).any(axis=1))[0]
        )
        raise MeshFormatError(
            f"{p}: triangle {bad_tri} refers to vertex {triangles[bad_tri].tolist()} "
            f"but the file has {len(vertices)} vertices"
        )
    space: Space = declared if declared is not None else assume_space
    if space == "LPS":
        vertices = vertices * np.array([-1.0, -1.0, 1.0])
    logger.debug(
        "%s: %d vertices, %d triangles, %s (%s)",
        p,
        len(vertices),
        len(triangles),
        space,
        "declared" if declared else "assumed",
    )
    return TriangleMesh(vertices, triangles, space, declared is not None, str(p))


def _declared_space(header: bytes) -> Space | None:
    """``vtkMRMLModelStorageNode::GetCoordinateSystemFromFileHeader``: exact substrings, RAS first."""
    if b"SPACE=RAS" in header:
        return "RAS"
    if b"SPACE=LPS" in header:
        return "LPS"
    return None


def _fan(polygons: list[list[int]]) -> IntArray:
    """Triangulate convex polygons as fans from their first vertex."""
    tris = [(poly[0], poly[k], poly[k + 1]) for poly in polygons for k in range(1, len(poly) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _strips(strips: list[list[int]]) -> IntArray:
    """Triangles of triangle strips, alternating orientation as VTK does."""
    tris: list[tuple[int, int, int]] = []
    for s in strips:
        for k in range(len(s) - 2):
            tris.append((s[k], s[k + 1], s[k + 2]) if k % 2 == 0 else (s[k + 1], s[k], s[k + 2]))
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _cells_from_offsets(offsets: IntArray, connectivity: IntArray, what: str) -> list[list[int]]:
    if len(offsets) == 0:
        return []
    if offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != len(connectivity):
        raise MeshFormatError(f"{what}: offsets do not match the connectivity ({len(connectivity)} entries)")
    return [connectivity[a:b].tolist() for a, b in zip(offsets[:-1], offsets[1:], strict=True)]


def _triangles_from_offsets(offsets: IntArray, connectivity: IntArray, what: str) -> IntArray:
    if (
        len(offsets) > 1
        and np.all(np.diff(offsets) == 3)
        and offsets[0] == 0
        and offsets[-1] == len(connectivity)
    ):
        return connectivity.reshape(-1, 3).astype(np.int64)
    return _fan(_cells_from_offsets(offsets, connectivity, what))


# --- STL ------------------------------------------------------------------------------------------------------


def _read_stl(data: bytes) -> tuple[FloatArray, IntArray, Space | None]:
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if len(data) == 84 + 50 * count:
            return _read_stl_binary(data, count)
    if data.lstrip()[:5].lower() == b"solid":
        return _read_stl_ascii(data)
    if len(data) < 84:
        raise MeshFormatError(f"binary STL is truncated ({len(data)} bytes, the header alone is 84)")
    (count,) = struct.unpack_from("<I", data, 80)
    raise MeshFormatError(
        f"binary STL declares {count} triangles ({84 + 50 * count} bytes) but the file has {len(data)} bytes"
    )


def _merge_corners(corners: FloatArray) -> tuple[FloatArray, IntArray]:
    """Shared vertices of STL facet corners (exact coordinate matches), via a byte view (much faster than axis=0)."""
    rows = np.ascontiguousarray(corners + 0.0)  # + 0.0 turns -0.0 into 0.0 so equal points have equal bytes
    keys = rows.view(np.dtype((np.void, rows.dtype.itemsize * 3))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return rows[first], inverse.reshape(-1, 3).astype(np.int64)


def _read_stl_binary(data: bytes, count: int) -> tuple[FloatArray, IntArray, Space | None]:
    record = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    facets = np.frombuffer(data, dtype=record, count=count, offset=84)
    corners = facets["corners"].reshape(-1, 3).astype(np.float64)
    if not np.all(np.isfinite(corners)):
        raise MeshFormatError("a facet corner is not finite (NaN or infinity)")
    vertices, triangles = _merge_corners(corners)
    return vertices, triangles, _declared_space(data[:80])


def _read_stl_ascii(data: bytes) -> tuple[FloatArray, IntArray, Space | None]:
    first_line, _, body = data.lstrip().partition(b"\n")
    body = body.lower()  # keywords are case-insensitive; numbers are unaffected
    if b"endsolid" not in body:
        raise MeshFormatError("ASCII STL is truncated (no 'endsolid')")
    facets = body.count(b"endfacet")
    rows = re.findall(rb"^[ \t]*vertex[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)[ \t]*\r?$", body, re.MULTILINE)
    vertex_lines = body.count(b"vertex")
    if len(rows) != vertex_lines:
        raise MeshFormatError(
            f"ASCII STL has {vertex_lines - len(rows)} vertex line(s) without exactly 3 numbers"
        )
    if len(rows) != 3 * facets:
        raise MeshFormatError(
            f"ASCII STL has {facets} facets but {len(rows)} vertex lines (expected {3 * facets})"
        )
    corners = np.array(rows).astype(np.float64).reshape(-1, 3) if rows else np.zeros((0, 3))
    if not np.all(np.isfinite(corners)):
        raise MeshFormatError("a facet corner is not finite (NaN or infinity)")
    vertices, triangles = _merge_corners(corners)
    return vertices, triangles, _declared_space(first_line)


# --- PLY ------------------------------------------------------------------------------------------------------


def ply_text(vertices: npt.ArrayLike, triangles: npt.ArrayLike) -> str:
    """An ASCII PLY of a RAS triangle surface, declared as 3D Slicer reads it (``comment SPACE=RAS``)."""
    points = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    header = (
        "ply\nformat ascii 1.0\ncomment SPACE=RAS\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rows = [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in points]
    rows += [f"3 {a} {b} {c}" for a, b, c in faces]
    return header + "\n".join(rows) + "\n"


def write_ply(path: str | Path, vertices: npt.ArrayLike, triangles: npt.ArrayLike) -> None:
    """Write :func:`ply_text` to ``path`` (its folder is created)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(ply_text(vertices, triangles), encoding="ascii")


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclass
class _PlyProperty:
    name: str
    dtype: str
    count_dtype: str | None = None  # set for list properties


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[_PlyProperty] = field(default_factory=list)


def _ply_type(name: str) -> str:
    try:
        return _PLY_TYPES[name]
    except KeyError:
        raise MeshFormatError(f"unknown PLY property type {name!r}") from None


def _read_ply(data: bytes) -> tuple[FloatArray, IntArray, Space | None]:
    end = re.search(rb"end_header[ \t]*\r?\n", data)
    if not data.startswith(b"ply") or end is None:
        raise MeshFormatError("not a PLY file (needs 'ply' ... 'end_header')")
    header = data[: end.start()].decode("ascii", errors="replace").splitlines()
    body = data[end.end() :]
    fmt = ""
    elements: list[_PlyElement] = []
    declared: Space | None = None
    for line in header[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "comment":
            declared = declared or _declared_space(line.encode())
        elif parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else ""
        elif parts[0] == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise MeshFormatError(f"bad PLY element line {line!r}")
            elements.append(_PlyElement(parts[1], int(parts[2])))
        elif parts[0] == "property":
            if not elements:
                raise MeshFormatError(f"PLY property before any element: {line!r}")
            if parts[1] == "list" and len(parts) == 5:
                elements[-1].properties.append(
                    _PlyProperty(parts[4], _ply_type(parts[3]), _ply_type(parts[2]))
                )
            elif len(parts) == 3:
                elements[-1].properties.append(_PlyProperty(parts[2], _ply_type(parts[1])))
            else:
                raise MeshFormatError(f"bad PLY property line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFormatError(f"unknown PLY format {fmt!r}")
    if fmt == "ascii":
        values = _ply_ascii(body, elements)
    else:
        values = _ply_binary(body, elements, "<" if fmt == "binary_little_endian" else ">")
    vertex_el = values.get("vertex")
    if vertex_el is None or not all(k in vertex_el for k in ("x", "y", "z")):
        raise MeshFormatError("PLY has no vertex element with x, y, z")
    vertices = np.column_stack([np.asarray(vertex_el[k], dtype=np.float64) for k in ("x", "y", "z")])
    face_el = values.get("face", {})
    faces = face_el.get("vertex_indices", face_el.get("vertex_index"))
    if faces is None:
        raise MeshFormatError("PLY has no face element with vertex_indices")
    polygons = cast(list[list[int]], faces)
    triangles = faces.astype(np.int64).reshape(-1, 3) if isinstance(faces, np.ndarray) else _fan(polygons)
    return vertices, triangles, declared


def _ply_ascii(body: bytes, elements: list[_PlyElement]) -> dict[str, dict[str, object]]:
    lines = [ln for ln in body.decode("ascii").splitlines() if ln.strip()]
    out: dict[str, dict[str, object]] = {}
    row = 0
    for el in elements:
        chunk = lines[row : row + el.count]
        if len(chunk) < el.count:
            raise MeshFormatError(
                f"PLY is truncated: element {el.name!r} declares {el.count} rows, found {len(chunk)}"
            )
        row += el.count
        if el.name not in ("vertex", "face"):
            continue
        if all(p.count_dtype is None for p in el.properties):
            table = np.array(" ".join(chunk).split(), dtype=np.float64)
            if table.size != el.count * len(el.properties):
                raise MeshFormatError(f"PLY element {el.name!r} has rows with the wrong number of values")
            table = table.reshape(el.count, len(el.properties))
            out[el.name] = {p.name: table[:, i] for i, p in enumerate(el.properties)}
            continue
        if len(el.properties) == 1 and el.properties[0].count_dtype is not None:
            try:
                flat = np.array(" ".join(chunk).split(), dtype=np.int64)
            except ValueError:
                flat = np.zeros(1, dtype=np.int64)  # not plain integers: the row-by-row path below explains
            if el.count and flat.size % el.count == 0:
                rows_table = flat.reshape(el.count, -1)
                if rows_table.shape[1] == 4 and np.all(
                    rows_table[:, 0] == 3
                ):  # all triangles: the common case
                    out[el.name] = {el.properties[0].name: rows_table[:, 1:]}
                    continue
        cols: dict[str, list[object]] = {p.name: [] for p in el.properties}
        for i, ln in enumerate(chunk):
            tokens = ln.split()
            pos = 0
            for p in el.properties:
                if p.count_dtype is None:
                    cols[p.name].append(float(tokens[pos]))
                    pos += 1
                else:
                    n = int(tokens[pos])
                    items = [int(t) for t in tokens[pos + 1 : pos + 1 + n]]
                    if len(items) != n:
                        raise MeshFormatError(
                            f"PLY {el.name} {i}: list declares {n} items, found {len(items)}"
                        )
                    cols[p.name].append(items)
                    pos += 1 + n
            if pos != len(tokens):
                raise MeshFormatError(f"PLY {el.name} {i}: expected {pos} values, found {len(tokens)}")
        out[el.name] = dict(cols)
    return out


def _ply_binary(body: bytes, elements: list[_PlyElement], order: str) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    pos = 0
    for el in elements:
        lists = [p for p in el.properties if p.count_dtype is not None]
        if not lists:
            dt = np.dtype([(f"p{i}", order + p.dtype) for i, p in enumerate(el.properties)])
            need = dt.itemsize * el.count
            if pos + need > len(body):
                raise MeshFormatError(f"PLY is truncated in element {el.name!r}")
            table = np.frombuffer(body, dtype=dt, count=el.count, offset=pos)
            pos += need
            out[el.name] = {p.name: table[f"p{i}"] for i, p in enumerate(el.properties)}
            continue
        fixed = _ply_binary_fixed_lists(body, pos, el, order)
        if fixed is not None:
            out[el.name], pos = fixed
            continue
        cols: dict[str, list[object]] = {p.name: [] for p in el.properties}
        for _ in range(el.count):
            for p in el.properties:
                if p.count_dtype is None:
                    size = np.dtype(p.dtype).itemsize
                    cols[p.name].append(np.frombuffer(body, order + p.dtype, 1, pos)[0])
                    pos += size
                else:
                    n = int(np.frombuffer(body, order + p.count_dtype, 1, pos)[0])
                    pos += np.dtype(p.count_dtype).itemsize
                    size = np.dtype(p.dtype).itemsize * n
                    if pos + size > len(body):
                        raise MeshFormatError(f"PLY is truncated in element {el.name!r}")
                    cols[p.name].append(np.frombuffer(body, order + p.dtype, n, pos).tolist())
                    pos += size
        out[el.name] = dict(cols)
    return out


def _ply_binary_fixed_lists(
    body: bytes, pos: int, el: _PlyElement, order: str
) -> tuple[dict[str, object], int] | None:
    """Fast path: every list in the element has 3 items (triangle faces). None when that is not so."""
    fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    for i, p in enumerate(el.properties):
        if p.count_dtype is None:
            fields.append((f"p{i}", order + p.dtype))
        else:
            fields.append((f"n{i}", order + p.count_dtype))
            fields.append((f"p{i}", order + p.dtype, (3,)))
    dt = np.dtype(fields)
    if pos + dt.itemsize * el.count > len(body):
        return None
    table = np.frombuffer(body, dtype=dt, count=el.count, offset=pos)
    for i, p in enumerate(el.properties):
        if p.count_dtype is not None and not np.all(table[f"n{i}"] == 3):
            return None
    return {p.name: table[f"p{i}"] for i, p in enumerate(el.properties)}, pos + dt.itemsize * el.count


# --- OBJ ------------------------------------------------------------------------------------------------------


def _read_obj(data: bytes) -> tuple[FloatArray, IntArray, Space | None]:
    vertices: list[list[float]] = []
    polygons: list[list[int]] = []
    header_lines: list[str] = []
    in_header = True  # vtkOBJReader's comment: the comment lines that open the file, up to any other line
    for number, raw in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        line = raw.strip()
        if line.startswith("#"):
            if in_header:
                header_lines.append(line[1:].lstrip())
            continue
        in_header = False
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            if len(parts) < 4:
                raise MeshFormatError(f"line {number}: vertex needs x y z, got {line!r}")
            vertices.append([float(t) for t in parts[1:4]])
        elif parts[0] == "f":
            if len(parts) < 4:
                raise MeshFormatError(f"line {number}: face needs at least 3 vertices, got {line!r}")
            poly = []
            for token in parts[1:]:
                index = int(token.split("/")[0])
                if index == 0:
                    raise MeshFormatError(f"line {number}: OBJ vertex indices start at 1, got 0")
                poly.append(index - 1 if index > 0 else len(vertices) + index)
            polygons.append(poly)
    header = "\n".join(header_lines)
    points = np.array(vertices, dtype=np.float64).reshape(-1, 3) * _obj_unit_scale(header)
    return points, _fan(polygons), _declared_space(header.encode())


def _obj_unit_scale(header: str) -> float:
    """``vtkMRMLModelStorageNode::GetCoordinateUnitScaleFromFileHeader``: the key is found case-insensitively,
    then ``<scale> <unit>`` follows it; only mm with a positive scale is a usable statement."""
    at = header.lower().find(_OBJ_UNIT_KEY)
    if at < 0:
        return 1.0
    tokens = header[at + len(_OBJ_UNIT_KEY) :].split(maxsplit=2)
    match = re.match(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", tokens[0]) if tokens else None
    scale = float(match.group(0)) if match else 0.0
    unit = (tokens[0][match.end() :] if match else "") or (tokens[1] if len(tokens) > 1 else "")
    stated = f"'1 unit = {' '.join(tokens[:2])}'"
    if unit.lower() != "mm":
        raise MeshFormatError(
            f"the OBJ header states {stated}: only mm can be converted (3D Slicer loads such a file unscaled); "
            "convert the model to mm"
        )
    if not scale > 0:
        raise MeshFormatError(f"the OBJ header states {stated}: the scale must be positive")
    return scale


# --- legacy VTK -----------------------------------------------------------------------------------------------

_VTK_TYPES = {
    "bit": "u1", "unsigned_char": "u1", "char": "i1", "unsigned_short": "u2", "short": "i2",
    "unsigned_int": "u4", "int": "i4", "unsigned_long": "u8", "long": "i8", "float": "f4", "double": "f8",
    "vtktypeint64": "i8", "vtktypeuint64": "u8", "vtkidtype": "i8", "vtktypeint32": "i4",
}  # fmt: skip


class _Cursor:
    """Reads a legacy VTK file: keyword lines, then ASCII tokens or big-endian binary blocks."""

    def __init__(self, data: bytes, binary: bool, pos: int) -> None:
        self.data = data
        self.binary = binary
        self.pos = pos

    def at_end(self) -> bool:
        return not self.data[self.pos :].strip()

    def line(self) -> str:
        while True:
            if self.pos >= len(self.data):
                raise MeshFormatError("legacy VTK file ends early (truncated)")
            nl = self.data.find(b"\n", self.pos)
            nl = len(self.data) if nl < 0 else nl
            text = self.data[self.pos : nl].decode("ascii", errors="replace").strip()
            self.pos = nl + 1
            if text:
                return text

    def values(self, count: int, vtk_type: str) -> npt.NDArray[np.generic]:
        code = _VTK_TYPES.get(vtk_type.lower())
        if code is None:
            raise MeshFormatError(f"unknown legacy VTK data type {vtk_type!r}")
        if self.binary:
            size = np.dtype(code).itemsize * count
            if self.pos + size > len(self.data):
                raise MeshFormatError("legacy VTK binary block is truncated")
            out = np.frombuffer(self.data, ">" + code, count, self.pos)
            self.pos += size
            if self.data[self.pos : self.pos + 1] == b"\n":
                self.pos += 1
            return out
        tokens: list[bytes] = []
        while len(tokens) < count:
            if self.pos >= len(self.data):
                raise MeshFormatError(
                    f"legacy VTK file ends early: expected {count} values, found {len(tokens)}"
                )
            nl = self.data.find(b"\n", self.pos)
            nl = len(self.data) if nl < 0 else nl
            tokens.extend(self.data[self.pos : nl].split())
            self.pos = nl + 1
        if len(tokens) != count:
            raise MeshFormatError(f"legacy VTK section has {len(tokens)} values where {count} were declared")
        return np.array(tokens, dtype=np.float64 if code[0] == "f" else np.int64)

    def strings(self, count: int) -> list[str]:
        out = []
        for _ in range(count):
            if not self.binary:
                out.append(self.line())
                continue
            # vtkDataWriter's binary string: the top 2 bits of the first byte select the length width.
            first = self.data[self.pos]
            width = {3: 1, 2: 2, 1: 4, 0: 8}[first >> 6]
            raw = bytearray(self.data[self.pos : self.pos + width])
            raw[0] &= 0x3F
            n = int.from_bytes(raw, "big")
            self.pos += width
            out.append(self.data[self.pos : self.pos + n].decode("utf-8", errors="replace"))
            self.pos += n
            if self.data[self.pos : self.pos + 1] == b"\n":
                self.pos += 1
        return out


def _read_legacy_vtk(data: bytes) -> tuple[FloatArray, IntArray, Space | None]:
    lines = data.split(b"\n", 3)
    if len(lines) < 4 or not lines[0].startswith(b"# vtk DataFile"):
        raise MeshFormatError("not a legacy VTK file (first line must be '# vtk DataFile Version ...')")
    declared = _declared_space(lines[1])
    kind = lines[2].strip().upper()
    if kind not in (b"ASCII", b"BINARY"):
        raise MeshFormatError(f"third line must be ASCII or BINARY, got {lines[2][:20]!r}")
    cur = _Cursor(data, kind == b"BINARY", len(lines[0]) + len(lines[1]) + len(lines[2]) + 3)
    dataset = cur.line().split()
    if dataset[:2] != ["DATASET", "POLYDATA"]:
        raise MeshFormatError(f"only DATASET POLYDATA is supported, got {' '.join(dataset)!r}")
    points: FloatArray | None = None
    triangles: list[IntArray] = []
    while not cur.at_end():
        parts = cur.line().split()
        key = parts[0].upper()
        if key == "FIELD":
            for _ in range(int(parts[2])):
                name, ncomp, ntuples, vtk_type = cur.line().split()[:4]
                # Slicer reads a legacy VTK file's space from its header line only, not from field data.
                if vtk_type.lower() in ("string", "utf8_string"):
                    cur.strings(int(ncomp) * int(ntuples))
                else:
                    cur.values(int(ncomp) * int(ntuples), vtk_type)
        elif key == "POINTS":
            points = cur.values(3 * int(parts[1]), parts[2]).astype(np.float64).reshape(-1, 3)
        elif key == "METADATA":
            while cur.pos < len(data) and data[cur.pos : cur.pos + 1] not in (b"\n", b""):
                cur.line()
        elif key in ("VERTICES", "LINES", "POLYGONS", "TRIANGLE_STRIPS"):
            cells = _legacy_cells(cur, int(parts[1]), int(parts[2]), key)
            if key == "POLYGONS":
                triangles.append(_fan(cells))
            elif key == "TRIANGLE_STRIPS":
                triangles.append(_strips(cells))
        elif key in ("POINT_DATA", "CELL_DATA"):
            break  # attributes follow; the geometry is complete
        else:
            raise MeshFormatError(f"unexpected legacy VTK section {parts[0]!r}")
    if points is None:
        raise MeshFormatError("legacy VTK file has no POINTS")
    tris = np.concatenate(triangles) if triangles else np.zeros((0, 3), dtype=np.int64)
    return points, tris, declared


def _legacy_cells(cur: _Cursor, first: int, second: int, key: str) -> list[list[int]]:
    save = cur.pos
    following = cur.line().split() if first >= 0 else []
    if following and following[0].upper() == "OFFSETS":
        # File version 5.x: "<KEY> nOffsets nConnectivity", then OFFSETS and CONNECTIVITY arrays.
        offsets = cur.values(first, following[1]).astype(np.int64)
        conn_line = cur.line().split()
        if conn_line[0].upper() != "CONNECTIVITY":
            raise MeshFormatError(f"{key}: CONNECTIVITY expected after OFFSETS")
        connectivity = cur.values(second, conn_line[1]).astype(np.int64)
        return _cells_from_offsets(offsets, connectivity, key)
    cur.pos = save
    flat = cur.values(second, "int").astype(np.int64)
    cells: list[list[int]] = []
    i = 0
    for _ in range(first):
        if i >= len(flat):
            raise MeshFormatError(f"{key}: declares {first} cells but the data ends after {len(cells)}")
        n = int(flat[i])
        cells.append(flat[i + 1 : i + 1 + n].tolist())
        if len(cells[-1]) != n:
            raise MeshFormatError(f"{key}: cell {len(cells) - 1} is truncated")
        i += 1 + n
    if i != len(flat):
        raise MeshFormatError(f"{key}: declares size {second} but the cells use {i}")
    return cells


# --- VTP (VTK XML PolyData) -----------------------------------------------------------------------------------

_VTP_TYPES = {
    "Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
    "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8", "String": "u1",
}  # fmt: skip


def _b64_chunks(text: bytes) -> bytes:
    """Decode base64 that may be several independently padded blocks (VTK encodes header and data apart)."""
    text = b"".join(text.split())
    pieces = re.findall(rb"[A-Za-z0-9+/]*=*", text)
    return b"".join(base64.b64decode(p) for p in pieces if p)


class _VtpDecoder:
    def __init__(self, root_attrib: dict[str, str], appended: bytes | None, appended_encoding: str) -> None:
        self.order = "<" if root_attrib.get("byte_order", "LittleEndian") == "LittleEndian" else ">"
        header_type = root_attrib.get("header_type", "UInt32")
        if header_type not in ("UInt32", "UInt64"):
            raise MeshFormatError(f"unsupported header_type {header_type!r}")
        self.header = self.order + ("u4" if header_type == "UInt32" else "u8")
        compressor = root_attrib.get("compressor", "")
        if compressor not in ("", "vtkZLibDataCompressor"):
            raise MeshFormatError(f"unsupported compressor {compressor!r} (only zlib)")
        self.compressed = bool(compressor)
        self.appended = appended
        self.appended_encoding = appended_encoding
        self.offsets: list[int] = []

    def _unpack(self, raw: bytes) -> bytes:
        hsize = np.dtype(self.header).itemsize
        if not self.compressed:
            (nbytes,) = np.frombuffer(raw, self.header, 1, 0)
            body = raw[hsize : hsize + int(nbytes)]
            if len(body) != nbytes:
                raise MeshFormatError("VTP data block is truncated")
            return body
        (nblocks,) = np.frombuffer(raw, self.header, 1, 0)
        head = np.frombuffer(raw, self.header, 3 + int(nblocks), 0)
        sizes = head[3:].astype(np.int64)
        pos = hsize * (3 + int(nblocks))
        out = []
        for size in sizes:
            out.append(zlib.decompress(raw[pos : pos + int(size)]))
            pos += int(size)
        return b"".join(out)

    def array(self, element: object, count: int) -> npt.NDArray[np.generic]:
        attrib: dict[str, str] = element.attrib  # type: ignore[attr-defined]
        code = _VTP_TYPES.get(attrib.get("type", ""))
        if code is None:
            raise MeshFormatError(f"unsupported DataArray type {attrib.get('type')!r}")
        fmt = attrib.get("format", "ascii")
        text: str = element.text or ""  # type: ignore[attr-defined]
        if fmt == "ascii":
            values = np.array(text.split(), dtype=np.float64 if code[0] == "f" else np.int64)
        elif fmt == "binary":
            values = np.frombuffer(self._unpack(_b64_chunks(text.encode())), self.order + code)
        elif fmt == "appended":
            if self.appended is None:
                raise MeshFormatError("DataArray is 'appended' but the file has no AppendedData")
            offset = int(attrib["offset"])
            if self.appended_encoding == "raw":
                values = np.frombuffer(self._unpack(self.appended[offset:]), self.order + code)
            else:
                later = [o for o in self.offsets if o > offset]
                stop = min(later) if later else len(self.appended)
                values = np.frombuffer(
                    self._unpack(_b64_chunks(self.appended[offset:stop])), self.order + code
                )
        else:
            raise MeshFormatError(f"unknown DataArray format {fmt!r}")
        if count >= 0 and len(values) != count:
            name = attrib.get("Name", "DataArray")
            raise MeshFormatError(f"{name} has {len(values)} values where {count} were expected")
        return values


def _read_vtp(data: bytes) -> tuple[FloatArray, IntArray, Space | None]:
    from defusedxml import ElementTree

    appended: bytes | None = None
    encoding = "raw"
    start = data.find(b"<AppendedData")
    if start >= 0:
        tag_end = data.find(b">", start)
        m = re.search(rb'encoding="(\w+)"', data[start:tag_end])
        encoding = m.group(1).decode() if m else "raw"
        underscore = data.find(b"_", tag_end)
        close = data.rfind(b"</AppendedData>")
        if underscore < 0 or close < underscore:
            raise MeshFormatError("AppendedData section is truncated")
        appended = data[underscore + 1 : close]
        data = data[:start] + b"<AppendedData/>" + data[close + len(b"</AppendedData>") :]
    try:
        root = ElementTree.fromstring(data)
    except ElementTree.ParseError as err:
        raise MeshFormatError(f"XML is malformed or truncated ({err})") from err
    if root.tag != "VTKFile" or root.attrib.get("type") != "PolyData":
        raise MeshFormatError("not a VTK XML PolyData file (VTKFile type='PolyData')")
    dec = _VtpDecoder(dict(root.attrib), appended, encoding)
    dec.offsets = [int(e.attrib["offset"]) for e in root.iter() if "offset" in e.attrib]
    declared: Space | None = None
    for arr in root.findall("./PolyData/FieldData/Array"):
        if arr.attrib.get("Name") == "SPACE" and arr.attrib.get("type") == "String":
            # GetCoordinateSystemFromFieldData: the array's first string, which contains RAS (tested first) or LPS.
            first = bytes(np.asarray(dec.array(arr, -1), dtype=np.uint8).tobytes()).split(b"\0")[0]
            declared = "RAS" if b"RAS" in first else "LPS" if b"LPS" in first else None
            break
    pieces = root.findall("./PolyData/Piece")
    if not pieces:
        raise MeshFormatError("VTP file has no PolyData Piece")
    all_points: list[FloatArray] = []
    all_tris: list[IntArray] = []
    base = 0
    for piece in pieces:
        npts = int(piece.attrib.get("NumberOfPoints", "0"))
        pts_el = piece.find("./Points/DataArray")
        if pts_el is None:
            raise MeshFormatError("VTP Piece has no Points")
        all_points.append(dec.array(pts_el, 3 * npts).astype(np.float64).reshape(-1, 3))
        for section, count_key in (("Polys", "NumberOfPolys"), ("Strips", "NumberOfStrips")):
            ncells = int(piece.attrib.get(count_key, "0"))
            if ncells == 0:
                continue
            conn_el = piece.find(f"./{section}/DataArray[@Name='connectivity']")
            offs_el = piece.find(f"./{section}/DataArray[@Name='offsets']")
            if conn_el is None or offs_el is None:
                raise MeshFormatError(f"VTP {section} needs connectivity and offsets arrays")
            offsets = np.concatenate([[0], dec.array(offs_el, ncells).astype(np.int64)])
            connectivity = dec.array(conn_el, -1).astype(np.int64)
            if section == "Polys":
                tris = _triangles_from_offsets(offsets, connectivity, section)
            else:
                tris = _strips(_cells_from_offsets(offsets, connectivity, section))
            all_tris.append(tris + base)
        base += npts
    tris_all = np.concatenate(all_tris) if all_tris else np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(all_points), tris_all, declared
