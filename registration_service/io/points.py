"""Labelled point lists: Slicer markups (.mrk.json, legacy .fcsv) and plain CSV, returned in RAS mm.

Accepted inputs:

- ``.mrk.json``: the first markup of ``"type": "Fiducial"``; its control points' ``position``;
  ``coordinateSystem`` ``"LPS"`` or ``"RAS"`` (absent means LPS, Slicer's default for markups files).
  Control points whose ``positionStatus`` is ``"undefined"`` or ``"missing"`` are skipped.
- ``.fcsv``: ``# CoordinateSystem = LPS|RAS|0|1`` (0 = RAS, 1 = LPS; absent means RAS, which is what Slicer
  wrote before the header existed); the ``# columns =`` line names the columns, default Slicer's order
  ``id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID``.
- ``.csv``/``.txt``: a header row naming ``x,y,z`` and optionally ``label`` (any order, case-insensitive,
  extra columns ignored), or no header and rows ``x,y,z`` or ``label,x,y,z``. Coordinates are RAS unless a
  comment line says ``# coordinate_system = LPS`` (also ``# CoordinateSystem = LPS``). Points without a label
  are numbered ``P-1``, ``P-2``, ...
"""

from __future__ import annotations

import csv
import io
import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from registration_service.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)

MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/main/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)
_LPS_TO_RAS = np.array([-1.0, -1.0, 1.0])
_FCSV_COLUMNS = [
    "id",
    "x",
    "y",
    "z",
    "ow",
    "ox",
    "oy",
    "oz",
    "vis",
    "sel",
    "lock",
    "label",
    "desc",
    "associatedNodeID",
]
_SPACE_NOTE = re.compile(r"#\s*(?:coordinate_?system)\s*[=:]\s*(\w+)", re.IGNORECASE)


class PointFormatError(ValueError):
    """A point file that cannot be used; the message names the file and the reason."""


@dataclass(frozen=True)
class PointSet:
    """Labelled points in RAS mm; ``positions`` is a read-only (N, 3) float64 array."""

    labels: tuple[str, ...]
    positions: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        self.positions.setflags(write=False)

    def __len__(self) -> int:
        return len(self.labels)


def load_points(path: str | Path) -> PointSet:
    """Read a point list; raise PointFormatError naming the file and the reason."""
    p = Path(path)
    name = p.name.lower()
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise PointFormatError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise PointFormatError(f"{p}: cannot read point file ({err})") from err
    try:
        if name.endswith(".json"):
            labels, positions = _read_markups_json(text)
        elif name.endswith(".fcsv"):
            labels, positions = _read_fcsv(text)
        elif name.endswith((".csv", ".txt")):
            labels, positions = _read_csv(text)
        else:
            raise PointFormatError(f"unknown point format {p.suffix!r}; expected .mrk.json, .fcsv or .csv")
    except PointFormatError as err:
        raise PointFormatError(f"{p}: {err}") from None
    if not labels:
        raise PointFormatError(f"{p}: no control points")
    arr = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise PointFormatError(f"{p}: point {bad + 1} ({labels[bad]!r}) has a coordinate that is not finite")
    logger.debug("%s: %d points", p, len(labels))
    return PointSet(tuple(labels), arr)


def _space(value: str, what: str) -> str:
    v = value.strip().upper()
    if v in ("LPS", "1"):
        return "LPS"
    if v in ("RAS", "0"):
        return "RAS"
    raise PointFormatError(f"{what} must be LPS or RAS, got {value!r}")


def _to_ras(positions: list[list[float]], space: str) -> list[list[float]]:
    if space == "LPS":
        return (np.asarray(positions, dtype=np.float64).reshape(-1, 3) * _LPS_TO_RAS).tolist()
    return positions


def _number(token: str, what: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise PointFormatError(f"{what} is not a number: {token!r}") from None


def _read_markups_json(text: str) -> tuple[list[str], list[list[float]]]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise PointFormatError(f"not valid JSON ({err})") from err
    markups = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(markups, list):
        raise PointFormatError("no 'markups' list (not a Slicer markups file)")
    fiducials = [m for m in markups if isinstance(m, dict) and m.get("type") == "Fiducial"]
    if not fiducials:
        types = sorted({str(m.get("type")) for m in markups if isinstance(m, dict)})
        raise PointFormatError(f"no markup of type 'Fiducial' (found {types or 'none'})")
    markup = fiducials[0]
    space = _space(str(markup.get("coordinateSystem", "LPS")), "coordinateSystem")
    labels: list[str] = []
    positions: list[list[float]] = []
    for i, cp in enumerate(markup.get("controlPoints") or []):
        if not isinstance(cp, dict):
            raise PointFormatError(f"control point {i + 1} is not an object")
        if cp.get("positionStatus") in ("undefined", "missing"):
            continue
        pos = cp.get("position")
        if not isinstance(pos, list) or len(pos) != 3:
            raise PointFormatError(f"control point {i + 1} needs a 3-element 'position', got {pos!r}")
        values = [_number(str(v), f"control point {i + 1} position") for v in pos]
        labels.append(str(cp.get("label") or f"P-{i + 1}"))
        positions.append(values)
    return labels, _to_ras(positions, space)


def _read_fcsv(text: str) -> tuple[list[str], list[list[float]]]:
    space = "RAS"
    columns = _FCSV_COLUMNS
    rows = []
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            key, _, value = stripped[1:].partition("=")
            key = key.strip().lower()
            if key == "coordinatesystem":
                space = _space(value, "CoordinateSystem")
            elif key == "columns":
                columns = [c.strip() for c in value.split(",")]
            continue
        rows.append(next(csv.reader([line])))
    missing = [c for c in ("x", "y", "z") if c not in columns]
    if missing:
        raise PointFormatError(f"'# columns' line lacks {', '.join(missing)}")
    index = {c: i for i, c in enumerate(columns)}
    labels, positions = [], []
    for n, row in enumerate(rows, start=1):
        if len(row) <= max(index["x"], index["y"], index["z"]):
            raise PointFormatError(f"row {n} has {len(row)} columns, fewer than the header's x, y, z")
        positions.append([_number(row[index[c]], f"row {n} {c}") for c in ("x", "y", "z")])
        label = row[index["label"]] if "label" in index and index["label"] < len(row) else ""
        labels.append(label or f"P-{n}")
    return labels, _to_ras(positions, space)


def _read_csv(text: str) -> tuple[list[str], list[list[float]]]:
    space = "RAS"
    lines = []
    for line in text.splitlines():
        if line.strip().startswith("#"):
            m = _SPACE_NOTE.match(line.strip())
            if m:
                space = _space(m.group(1), "coordinate_system")
            continue
        if line.strip():
            lines.append(line)
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    if not rows:
        return [], []
    head = [c.strip().lower() for c in rows[0]]
    if {"x", "y", "z"} <= set(head):
        index = {c: i for i, c in enumerate(head)}
        body = rows[1:]
    elif len(head) in (3, 4) and all(_is_number(c) for c in head[-3:]):
        index = {"x": len(head) - 3, "y": len(head) - 2, "z": len(head) - 1}
        if len(head) == 4:
            index["label"] = 0
        body = rows
    else:
        raise PointFormatError(f"bad columns {rows[0]!r}: expected a header 'label,x,y,z' or 'x,y,z'")
    labels, positions = [], []
    width = max(index.values()) + 1
    for n, row in enumerate(body, start=1):
        if len(row) < width:
            raise PointFormatError(f"row {n} has {len(row)} columns, expected {width}")
        positions.append([_number(row[index[c]].strip(), f"row {n} {c}") for c in ("x", "y", "z")])
        label = row[index["label"]].strip() if "label" in index else ""
        labels.append(label or f"P-{n}")
    return labels, _to_ras(positions, space)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def write_markups_json(
    path: str | Path,
    labels: Sequence[str],
    positions: npt.ArrayLike,
    *,
    name: str = "F",
    coordinate_system: str = "LPS",
    description: Sequence[str] | None = None,
) -> None:
    """Write RAS points as a Slicer point list (markups schema v1.0.3), stored in ``coordinate_system``.

    The file is written atomically (temporary file, fsync, rename).
    """
    pts = np.asarray(positions, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PointFormatError(f"positions must be (N, 3), got shape {pts.shape}")
    if len(labels) != len(pts):
        raise PointFormatError(f"{len(labels)} labels for {len(pts)} points")
    if not np.all(np.isfinite(pts)):
        raise PointFormatError("positions contain NaN or infinity")
    space = _space(coordinate_system, "coordinate_system")
    stored = pts * _LPS_TO_RAS if space == "LPS" else pts
    control_points: list[dict[str, Any]] = []
    for i, (label, pos) in enumerate(zip(labels, stored, strict=True)):
        control_points.append(
            {
                "id": str(i + 1),
                "label": str(label),
                "description": description[i] if description else "",
                "associatedNodeID": "",
                "position": [float(v) for v in pos],
                "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0]
                if space == "LPS"
                else [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "selected": True,
                "locked": False,
                "visibility": True,
                "positionStatus": "defined",
            }
        )
    doc = {
        "@schema": MARKUPS_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "name": name,
                "coordinateSystem": space,
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(control_points),
                "controlPoints": control_points,
                "measurements": [],
            }
        ],
    }
    atomic_write_text(path, json.dumps(doc, indent=4) + "\n")
