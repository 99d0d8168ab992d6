"""Tool definition (.rom / SROM image) layout, reverse-engineered (ndi-capi.md §10). Little-endian."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from .errors import NdiProtocolError

ROM_SIZE = 752
MAX_MARKERS = 20
MAX_FACES = 8

MAIN_TYPE_REFERENCE = 0x01
MAIN_TYPE_POINTER = 0x02
MAIN_TYPE_BUTTON_BOX = 0x03
MAIN_TYPE_USER_DEFINED = 0x04

SUBTYPE_REMOVABLE_TIP = 0
SUBTYPE_FIXED_TIP = 1
SUBTYPE_UNDEFINED = 2

MARKER_PASSIVE_SPHERE = 41

_OFF_CHECKSUM = 4
_OFF_SUBTYPE = 12
_OFF_MAIN_TYPE = 15
_OFF_REVISION = 16
_OFF_MAX_ANGLE = 24
_OFF_MARKER_COUNT = 28
_OFF_MIN_MARKERS = 32
_OFF_MAX_ERROR = 36
_OFF_MARKERS = 72
_OFF_NORMALS = 312
_OFF_SEQUENCE = 552
_OFF_MANUFACTURER = 580
_OFF_PART_NUMBER = 592
_OFF_FACES = 613
_OFF_GROUPS = 633
_OFF_MARKER_TYPE = 655
_OFF_FACE_NORMALS = 656


@dataclass(frozen=True, eq=False)
class ToolDefinition:
    """The tracking-relevant contents of a tool definition. Positions in mm in the tool frame."""

    markers: np.ndarray  # (N, 3)
    main_type: int = MAIN_TYPE_USER_DEFINED
    subtype: int = SUBTYPE_UNDEFINED
    min_markers: int = 3
    max_marker_error_mm: float = 2.0
    part_number: str = ""
    manufacturer: str = ""
    marker_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3)
    max_marker_angle_deg: int = 90
    revision: int = 0
    marker_type: int = MARKER_PASSIVE_SPHERE
    marker_faces: tuple[int, ...] = ()
    face_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (F, 3)

    @property
    def marker_count(self) -> int:
        return int(self.markers.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ToolDefinition):
            return NotImplemented
        return build_rom(self) == build_rom(other)

    __hash__ = None  # type: ignore[assignment]


def rom_checksum(data: bytes | bytearray) -> int:
    """Sum of bytes 6..end, mod 2**16 (stored at bytes 4-5)."""
    return sum(data[6:]) & 0xFFFF


def parse_rom(data: bytes, *, verify_checksum: bool = True) -> ToolDefinition:
    """Decode a .rom file or an SROM image written by PVWR (trailing zero padding is allowed)."""
    if len(data) < ROM_SIZE:
        raise NdiProtocolError(f"tool definition too short: {len(data)} bytes, expected at least {ROM_SIZE}")
    if data[0:3] != b"NDI":
        raise NdiProtocolError(f"tool definition has bad magic {bytes(data[0:3])!r} (expected b'NDI')")
    (stored,) = struct.unpack_from("<H", data, _OFF_CHECKSUM)
    if verify_checksum and stored != rom_checksum(data):
        raise NdiProtocolError(
            f"tool definition checksum mismatch: stored {stored:04X}, computed {rom_checksum(data):04X}"
        )
    count = data[_OFF_MARKER_COUNT]
    if not 3 <= count <= MAX_MARKERS:
        raise NdiProtocolError(f"tool definition marker count {count} outside 3..{MAX_MARKERS}")
    min_markers = data[_OFF_MIN_MARKERS]
    if not 3 <= min_markers <= count:
        raise NdiProtocolError(f"tool definition minimum markers {min_markers} outside 3..{count}")
    markers = np.frombuffer(bytes(data), "<f4", count * 3, _OFF_MARKERS).reshape(count, 3).astype(float)
    normals = np.frombuffer(bytes(data), "<f4", count * 3, _OFF_NORMALS).reshape(count, 3).astype(float)
    if not (np.isfinite(markers).all() and np.isfinite(normals).all()):
        raise NdiProtocolError("tool definition has non-finite marker coordinates")
    faces = tuple(data[_OFF_FACES : _OFF_FACES + count])
    n_faces = max(faces) + 1 if faces else 0
    if n_faces > MAX_FACES:
        raise NdiProtocolError(f"tool definition uses {n_faces} faces, at most {MAX_FACES}")
    face_normals = np.frombuffer(bytes(data), "<f4", n_faces * 3, _OFF_FACE_NORMALS).reshape(n_faces, 3)
    (max_error,) = struct.unpack_from("<f", data, _OFF_MAX_ERROR)

    def text(offset: int, width: int) -> str:
        return bytes(data[offset : offset + width]).split(b"\0", 1)[0].decode("ascii", "replace").strip()

    return ToolDefinition(
        markers=markers,
        main_type=data[_OFF_MAIN_TYPE],
        subtype=data[_OFF_SUBTYPE],
        min_markers=min_markers,
        max_marker_error_mm=float(max_error),
        part_number=text(_OFF_PART_NUMBER, 20),
        manufacturer=text(_OFF_MANUFACTURER, 12),
        marker_normals=normals,
        max_marker_angle_deg=data[_OFF_MAX_ANGLE],
        revision=struct.unpack_from("<H", data, _OFF_REVISION)[0],
        marker_type=data[_OFF_MARKER_TYPE],
        marker_faces=faces,
        face_normals=face_normals.astype(float),
    )


def build_rom(definition: ToolDefinition) -> bytes:
    """Encode ``definition`` as a 752-byte .rom with its checksum at bytes 4-5."""
    d = definition
    markers = np.asarray(d.markers, dtype=float)
    n = markers.shape[0] if markers.ndim == 2 else 0
    if markers.ndim != 2 or markers.shape[1] != 3 or not 3 <= n <= MAX_MARKERS:
        raise ValueError(f"markers must be (N, 3) with 3 <= N <= {MAX_MARKERS}, got {markers.shape}")
    if not np.isfinite(markers).all():
        raise ValueError("marker coordinates must be finite")
    if not 3 <= d.min_markers <= n:
        raise ValueError(f"min_markers {d.min_markers} outside 3..{n}")
    normals = np.asarray(d.marker_normals, dtype=float)
    if normals.size == 0:
        normals = np.tile([1.0, 0.0, 0.0], (n, 1))
    if normals.shape != (n, 3):
        raise ValueError(f"marker_normals must be ({n}, 3), got {normals.shape}")
    faces = d.marker_faces or (0,) * n
    if len(faces) != n or max(faces) >= MAX_FACES:
        raise ValueError("marker_faces needs one face index < 8 per marker")
    face_normals = np.asarray(d.face_normals, dtype=float)
    if face_normals.size == 0:
        face_normals = np.tile([1.0, 0.0, 0.0], (max(faces) + 1, 1))
    if face_normals.ndim != 2 or face_normals.shape[1] != 3 or face_normals.shape[0] > MAX_FACES:
        raise ValueError("face_normals must be (F, 3) with F <= 8")
    for text, width, what in ((d.manufacturer, 12, "manufacturer"), (d.part_number, 20, "part number")):
        if len(text) > width or not text.isascii():
            raise ValueError(f"{what} {text!r} does not fit {width} ASCII chars")
    for value, what in (
        (d.main_type, "main type"),
        (d.subtype, "subtype"),
        (d.marker_type, "marker type"),
        (d.max_marker_angle_deg, "max marker angle"),
    ):
        if not 0 <= value <= 0xFF:
            raise ValueError(f"{what} {value} does not fit a byte")

    out = bytearray(ROM_SIZE)
    out[0:3] = b"NDI"
    out[8] = 1
    out[_OFF_SUBTYPE] = d.subtype
    out[_OFF_MAIN_TYPE] = d.main_type
    struct.pack_into("<H", out, _OFF_REVISION, d.revision)
    out[20] = 1  # sequence number 1, no date
    out[_OFF_MAX_ANGLE] = d.max_marker_angle_deg
    out[_OFF_MARKER_COUNT] = n
    out[_OFF_MIN_MARKERS] = d.min_markers
    struct.pack_into("<f", out, _OFF_MAX_ERROR, d.max_marker_error_mm)
    out[69] = 8
    struct.pack_into(f"<{3 * n}f", out, _OFF_MARKERS, *markers.ravel())
    struct.pack_into(f"<{3 * n}f", out, _OFF_NORMALS, *normals.ravel())
    out[_OFF_SEQUENCE : _OFF_SEQUENCE + MAX_MARKERS] = bytes(range(MAX_MARKERS))
    out[572:577] = bytes([31, 31, 31, 31, 9])
    out[_OFF_MANUFACTURER : _OFF_MANUFACTURER + len(d.manufacturer)] = d.manufacturer.encode("ascii")
    out[_OFF_PART_NUMBER : _OFF_PART_NUMBER + len(d.part_number)] = d.part_number.encode("ascii")
    out[612] = 9
    out[_OFF_FACES : _OFF_FACES + n] = bytes(faces)
    out[653] = 128
    out[_OFF_MARKER_TYPE] = d.marker_type
    struct.pack_into(f"<{face_normals.size}f", out, _OFF_FACE_NORMALS, *face_normals.ravel())
    struct.pack_into("<H", out, _OFF_CHECKSUM, rom_checksum(out))
    return bytes(out)
