"""Reply framing and classification (device → host), ndi-capi.md §2 and §7.

ASCII replies are ``text<CRC4>\\r``; a BX reply is binary, starts with bytes ``C4 A5`` and carries its
own length, so it is framed by that length rather than by a CR.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .crc import crc16, crc16_hex
from .errors import NdiCrcError, NdiDeviceError, NdiProtocolError, error_text, warning_text

BX_START = b"\xc4\xa5"
BX_HEADER_SIZE = 6
BX_OVERHEAD = 8  # header (6) + body CRC (2)
# Longest ASCII reply we keep buffering while waiting for its CR (a TX with every handle and strays is
# far shorter); beyond it the bytes are discarded as garbage.
MAX_ASCII_REPLY = 8192


@dataclass(frozen=True)
class OkayReply:
    pass


@dataclass(frozen=True)
class ResetReply:
    pass


@dataclass(frozen=True)
class ErrorReply:
    code: int
    text: str

    def to_exception(self) -> NdiDeviceError:
        return NdiDeviceError(self.code, self.text)


@dataclass(frozen=True)
class WarningReply:
    code: int
    text: str


@dataclass(frozen=True)
class TextReply:
    text: str


@dataclass(frozen=True)
class BinaryReply:
    """A CRC-checked BX frame; ``payload`` is the body between the header CRC and the body CRC."""

    payload: bytes
    frame: bytes


Reply = OkayReply | ResetReply | ErrorReply | WarningReply | TextReply | BinaryReply


def frame_reply(text: str) -> bytes:
    """``text`` + its CRC as 4 upper-case hex digits + CR, as the device sends it."""
    data = text.encode("ascii")
    return data + crc16_hex(data) + b"\r"


def frame_bx(body: bytes) -> bytes:
    """Wrap a BX body in its header (start, length, header CRC) and body CRC, all little-endian."""
    if len(body) > 0xFFFF:
        raise ValueError("BX body longer than 65535 bytes")
    head = BX_START + struct.pack("<H", len(body))
    return head + struct.pack("<H", crc16(head)) + body + struct.pack("<H", crc16(body))


class ReplyFramer:
    """Splits a byte stream into complete replies, independent of how the stream was chunked.

    Frames are returned raw (unchecked); pass each to :func:`parse_reply`. A binary header whose CRC is
    wrong is not trusted for its length: its first byte is discarded and framing resynchronises.
    ``discarded`` counts bytes dropped that way.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.discarded = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        frames: list[bytes] = []
        while self._buf:
            buf = self._buf
            if buf[0] == BX_START[0] and (len(buf) < 2 or buf[1] == BX_START[1]):
                if len(buf) < BX_HEADER_SIZE:
                    break
                (crc_header,) = struct.unpack_from("<H", buf, 4)
                if crc16(bytes(buf[:4])) != crc_header:
                    del buf[0]
                    self.discarded += 1
                    continue
                (length,) = struct.unpack_from("<H", buf, 2)
                total = length + BX_OVERHEAD
                if len(buf) < total:
                    break
                frames.append(bytes(buf[:total]))
                del buf[:total]
                continue
            end = buf.find(b"\r", 0, MAX_ASCII_REPLY)
            if end < 0:
                if len(buf) >= MAX_ASCII_REPLY:
                    self.discarded += MAX_ASCII_REPLY
                    del buf[:MAX_ASCII_REPLY]
                    continue
                break
            frames.append(bytes(buf[: end + 1]))
            del buf[: end + 1]
        return frames

    @property
    def pending(self) -> int:
        """Bytes buffered towards an incomplete reply."""
        return len(self._buf)

    def clear(self) -> None:
        self._buf.clear()


def parse_reply(frame: bytes) -> Reply:
    """Check the CRC of one framed reply and classify it. Raises NdiProtocolError / NdiCrcError."""
    if frame.startswith(BX_START):
        return _parse_binary(frame)
    if not frame.endswith(b"\r"):
        raise NdiProtocolError(f"reply not terminated by CR: {frame[:40]!r}")
    if len(frame) < 5:
        raise NdiProtocolError(f"reply too short for a CRC: {frame!r}")
    body, crc_text = frame[:-5], frame[-5:-1]
    try:
        crc_value = int(crc_text.decode("ascii"), 16)
    except (UnicodeDecodeError, ValueError) as exc:
        raise NdiCrcError(f"reply CRC field is not hex: {crc_text!r}") from exc
    if crc16(body) != crc_value:
        raise NdiCrcError(f"reply CRC mismatch: got {crc_value:04X}, computed {crc16(body):04X}")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise NdiProtocolError("reply text is not ASCII") from exc
    if text == "OKAY":
        return OkayReply()
    if text == "RESET":
        return ResetReply()
    for prefix in ("ERROR", "WARNING"):
        if text.startswith(prefix) and len(text) == len(prefix) + 2:
            try:
                code = int(text[len(prefix) :], 16)
            except ValueError:
                break
            if prefix == "ERROR":
                return ErrorReply(code, error_text(code))
            return WarningReply(code, warning_text(code))
    return TextReply(text)


def _parse_binary(frame: bytes) -> BinaryReply:
    if len(frame) < BX_OVERHEAD:
        raise NdiProtocolError(f"binary reply truncated ({len(frame)} bytes)")
    (crc_header,) = struct.unpack_from("<H", frame, 4)
    if crc16(frame[:4]) != crc_header:
        raise NdiCrcError("binary reply header CRC mismatch")
    (length,) = struct.unpack_from("<H", frame, 2)
    if len(frame) != length + BX_OVERHEAD:
        raise NdiProtocolError(
            f"binary reply length field says {length + BX_OVERHEAD} bytes, got {len(frame)}"
        )
    body = frame[BX_HEADER_SIZE:-2]
    (crc_body,) = struct.unpack_from("<H", frame, len(frame) - 2)
    if crc16(body) != crc_body:
        raise NdiCrcError("binary reply body CRC mismatch")
    return BinaryReply(body, frame)
