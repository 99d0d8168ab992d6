"""TX and BX tracking replies (ndi-capi.md §6, §7, §8) and pose conversions."""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

import numpy as np

from .errors import NdiProtocolError
from .replies import BX_START, BinaryReply, TextReply, frame_bx, frame_reply, parse_reply

# Reply option bits (§6).
OPTION_TRANSFORMS = 0x0001
OPTION_ALL_TRANSFORMS = 0x0800
SUPPORTED_OPTIONS = OPTION_TRANSFORMS | OPTION_ALL_TRANSFORMS

# Port status bits (§8.1, §8.3).
PORT_OCCUPIED = 0x01
PORT_SWITCH_1 = 0x02
PORT_SWITCH_2 = 0x04
PORT_SWITCH_3 = 0x08
PORT_INITIALIZED = 0x10
PORT_ENABLED = 0x20
PORT_OUT_OF_VOLUME = 0x40
PORT_PARTIALLY_OUT_OF_VOLUME = 0x80
PORT_TRACKED = PORT_OCCUPIED | PORT_INITIALIZED | PORT_ENABLED  # 0x31, a normally tracked passive tool

FRAME_MODULUS = 1 << 32


class HandleStatus(enum.IntEnum):
    """Per-handle status as BX encodes it (§8.4)."""

    VALID = 0x01
    MISSING = 0x02
    DISABLED = 0x04


Quaternion = tuple[float, float, float, float]
Vector3 = tuple[float, float, float]


@dataclass(frozen=True)
class ToolTransform:
    """One handle's entry in a TX/BX reply. ``quaternion`` is (q0, qx, qy, qz), ``translation`` in mm,
    ``error`` the RMS marker fit error in mm; all three are None unless ``status`` is VALID."""

    handle: int
    status: HandleStatus
    quaternion: Quaternion | None = None
    translation: Vector3 | None = None
    error: float | None = None
    port_status: int = 0
    frame: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.handle <= 0xFF:
            raise ValueError(f"port handle {self.handle} out of range 0..255")
        valid = self.status is HandleStatus.VALID
        present = (self.quaternion is not None, self.translation is not None, self.error is not None)
        if valid and not all(present):
            raise ValueError("a VALID tool needs quaternion, translation and error")
        if not valid and any(present):
            raise ValueError(f"a {self.status.name} tool carries no transform")
        if not 0 <= self.port_status < 1 << 32 or not 0 <= self.frame < FRAME_MODULUS:
            raise ValueError("port status and frame number are u32")


@dataclass(frozen=True)
class TrackingReply:
    tools: tuple[ToolTransform, ...]
    system_status: int = 0

    def tool(self, handle: int) -> ToolTransform | None:
        for t in self.tools:
            if t.handle == handle:
                return t
        return None


def frame_delta(a: int, b: int) -> int:
    """Frames from ``a`` to ``b`` on the wrapping u32 counter, as a signed int in [-2**31, 2**31)."""
    return ((b - a + (1 << 31)) % FRAME_MODULUS) - (1 << 31)


def _check_option(option: int) -> None:
    if option & ~SUPPORTED_OPTIONS or not option & OPTION_TRANSFORMS:
        raise ValueError(f"reply option 0x{option:04X} not supported (use 0x0001 or 0x0801)")


# --- TX ------------------------------------------------------------------------------------------


def _signed_field(value: float, scale: int, width: int, what: str) -> str:
    n = round(value * scale)
    if abs(n) >= 10 ** (width - 1):
        raise ValueError(f"{what} {value} does not fit the TX field")
    return f"{'-' if n < 0 else '+'}{abs(n):0{width - 1}d}"


def tx_text(reply: TrackingReply, option: int = 0x0801) -> str:
    """The TX reply text (without CRC) for option 0x0001 / 0x0801."""
    _check_option(option)
    parts = [f"{len(reply.tools):02X}"]
    for t in reply.tools:
        parts.append(f"{t.handle:02X}")
        if t.status is HandleStatus.VALID:
            assert t.quaternion is not None and t.translation is not None and t.error is not None
            parts.extend(_signed_field(q, 10000, 6, "quaternion component") for q in t.quaternion)
            parts.extend(_signed_field(x, 100, 7, "translation") for x in t.translation)
            parts.append(_signed_field(t.error, 10000, 6, "error"))
        else:
            parts.append(t.status.name)
        parts.append(f"{t.port_status:08X}{t.frame:08X}\n")
    parts.append(f"{reply.system_status & 0xFFFF:04X}")
    return "".join(parts)


def encode_tx(reply: TrackingReply, option: int = 0x0801) -> bytes:
    """The complete TX reply as the device sends it (text, CRC, CR)."""
    return frame_reply(tx_text(reply, option))


class _Cursor:
    def __init__(self, text: str) -> None:
        self.text = text
        self.pos = 0

    def take(self, n: int, what: str) -> str:
        if self.pos + n > len(self.text):
            raise NdiProtocolError(f"TX reply truncated while reading {what} at offset {self.pos}")
        s = self.text[self.pos : self.pos + n]
        self.pos += n
        return s

    def hex(self, n: int, what: str) -> int:
        s = self.take(n, what)
        try:
            if not all(c in "0123456789abcdefABCDEF" for c in s):
                raise ValueError
            return int(s, 16)
        except ValueError:
            raise NdiProtocolError(f"TX {what} is not hex: {s!r}") from None

    def signed(self, n: int, scale: int, what: str) -> float:
        s = self.take(n, what)
        if s[0] not in "+-" or not (s[1:].isascii() and s[1:].isdigit()):
            raise NdiProtocolError(f"TX {what} is not a signed decimal field: {s!r}")
        return int(s) / scale

    def startswith(self, word: str) -> bool:
        return self.text.startswith(word, self.pos)


def parse_tx(text: str | bytes, option: int = 0x0801) -> TrackingReply:
    """Parse a TX reply for option 0x0001/0x0801: its text (without CRC), or the framed bytes.

    ``UNOCCUPIED`` handles are skipped, as ndicapi does.
    """
    _check_option(option)
    if isinstance(text, bytes | bytearray):
        reply = parse_reply(bytes(text))
        if not isinstance(reply, TextReply):
            raise NdiProtocolError(f"expected a TX text reply, got {reply!r}")
        text = reply.text
    c = _Cursor(text)
    count = c.hex(2, "handle count")
    tools: list[ToolTransform] = []
    for _ in range(count):
        handle = c.hex(2, "port handle")
        if c.startswith("UNOCCUPIED"):
            end = text.find("\n", c.pos)
            if end < 0:
                raise NdiProtocolError("TX reply truncated after UNOCCUPIED")
            c.pos = end + 1
            continue
        if c.startswith("MISSING"):
            c.pos += len("MISSING")
            port, frame = c.hex(8, "port status"), c.hex(8, "frame number")
            tools.append(ToolTransform(handle, HandleStatus.MISSING, port_status=port, frame=frame))
        elif c.startswith("DISABLED"):
            c.pos += len("DISABLED")
            port = frame = 0
            if not c.startswith("\n"):
                port, frame = c.hex(8, "port status"), c.hex(8, "frame number")
            tools.append(ToolTransform(handle, HandleStatus.DISABLED, port_status=port, frame=frame))
        else:
            q = tuple(c.signed(6, 10000, "quaternion") for _ in range(4))
            tr = tuple(c.signed(7, 100, "translation") for _ in range(3))
            err = c.signed(6, 10000, "error")
            port, frame = c.hex(8, "port status"), c.hex(8, "frame number")
            tools.append(ToolTransform(handle, HandleStatus.VALID, q, tr, err, port, frame))  # type: ignore[arg-type]
        if c.take(1, "line feed") != "\n":
            raise NdiProtocolError(f"TX reply: expected LF after handle {handle:02X} at offset {c.pos - 1}")
    system_status = c.hex(4, "system status")
    if c.pos != len(text):
        raise NdiProtocolError(f"TX reply has {len(text) - c.pos} unexpected trailing characters")
    return TrackingReply(tuple(tools), system_status)


# --- BX ------------------------------------------------------------------------------------------


def bx_body(reply: TrackingReply, option: int = 0x0801) -> bytes:
    _check_option(option)
    if len(reply.tools) > 0xFF:
        raise ValueError("too many handles for one BX reply")
    out = bytearray([len(reply.tools)])
    for t in reply.tools:
        out += bytes([t.handle, int(t.status)])
        if t.status is HandleStatus.DISABLED:
            continue
        if t.status is HandleStatus.VALID:
            assert t.quaternion is not None and t.translation is not None and t.error is not None
            out += struct.pack("<8f", *t.quaternion, *t.translation, t.error)
        out += struct.pack("<II", t.port_status, t.frame)
    out += struct.pack("<H", reply.system_status & 0xFFFF)
    return bytes(out)


def encode_bx(reply: TrackingReply, option: int = 0x0801) -> bytes:
    """The complete binary BX reply (header, body, CRCs) for option 0x0001 / 0x0801."""
    return frame_bx(bx_body(reply, option))


def parse_bx(frame: bytes, option: int = 0x0801) -> TrackingReply:
    """Parse a complete BX frame (starting ``C4 A5``) for option 0x0001/0x0801; CRCs are checked."""
    _check_option(option)
    if not frame.startswith(BX_START):
        reply = parse_reply(frame)  # an ASCII ERROR in answer to BX raises here or below
        raise NdiProtocolError(f"expected a binary BX reply, got {reply!r}")
    binary = parse_reply(frame)
    assert isinstance(binary, BinaryReply)
    return parse_bx_body(binary.payload)


def parse_bx_body(body: bytes) -> TrackingReply:
    if not body:
        raise NdiProtocolError("empty BX body")
    pos = 1
    tools: list[ToolTransform] = []

    def need(n: int, what: str) -> None:
        if pos + n > len(body):
            raise NdiProtocolError(f"BX body truncated while reading {what} at offset {pos}")

    for _ in range(body[0]):
        need(2, "handle and status")
        handle, status_code = body[pos], body[pos + 1]
        pos += 2
        try:
            status = HandleStatus(status_code)
        except ValueError:
            raise NdiProtocolError(f"BX handle {handle:02X} has unknown status 0x{status_code:02X}") from None
        if status is HandleStatus.DISABLED:
            tools.append(ToolTransform(handle, status))
            continue
        q = tr = None
        err = None
        if status is HandleStatus.VALID:
            need(32, "transform")
            v = struct.unpack_from("<8f", body, pos)
            pos += 32
            if not all(math.isfinite(x) for x in v):
                raise NdiProtocolError(f"BX handle {handle:02X}: non-finite transform values")
            q, tr, err = (v[0], v[1], v[2], v[3]), (v[4], v[5], v[6]), v[7]
        need(8, "port status and frame")
        port, frame_number = struct.unpack_from("<II", body, pos)
        pos += 8
        tools.append(ToolTransform(handle, status, q, tr, err, port, frame_number))
    need(2, "system status")
    (system_status,) = struct.unpack_from("<H", body, pos)
    pos += 2
    if pos != len(body):
        raise NdiProtocolError(f"BX body has {len(body) - pos} unexpected trailing bytes")
    return TrackingReply(tuple(tools), system_status)


# --- pose conversions -----------------------------------------------------------------------------------


def quaternion_to_matrix(q: Quaternion) -> np.ndarray:
    """3x3 rotation of the Hamilton quaternion (q0, qx, qy, qz); normalised first (§8.5)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"quaternion {q} cannot be normalised")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rotation: np.ndarray) -> Quaternion:
    """Unit quaternion (q0 ≥ 0, qx, qy, qz) of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def pose_matrix(tool: ToolTransform) -> np.ndarray:
    """ToolToTracker as a 4x4 float64 matrix in mm: p_tracker = R(q)·p_tool + t. VALID tools only."""
    if tool.status is not HandleStatus.VALID or tool.quaternion is None or tool.translation is None:
        raise ValueError(f"handle {tool.handle:02X} is {tool.status.name}: no pose")
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(tool.quaternion)
    m[:3, 3] = tool.translation
    return m
