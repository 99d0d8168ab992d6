"""Fast TRANSFORM encoding for the per-frame path, byte-identical to :func:`protocols.igtl.codec.encode_message`.

Per transform name the constant parts (header fields, v2 extended header and the ``TransformStatus`` /
``TransformValid`` metadata for each status) are produced once *by the codec itself* and cut out of its
output; per frame only the 48-byte matrix, the timestamp and the CRC-64 change. A unit test checks the
result against ``encode_message`` for both header versions.
"""

from __future__ import annotations

import struct

import numpy as np

from protocols.igtl.codec import HEADER_SIZE, Message, TransformBody, encode_message, timestamp_to_wire
from protocols.igtl.crc64 import crc64

_HEADER = struct.Struct(">H12s20sQQQ")
_CONTENT_SIZE = 48
_EXT_SIZE = 12


class TransformEncoder:
    """Encodes TRANSFORM ``name`` at header v1 and v2 (with PLUS status metadata)."""

    def __init__(self, name: str) -> None:
        self.name = name
        sample = Message("TRANSFORM", name, TransformBody(np.eye(4)), 0.0, {}, header_version=1)
        header = encode_message(sample)[:HEADER_SIZE]
        self._type_field = header[2:14]
        self._name_field = header[14:34]
        self._v2_parts: dict[tuple[str, bool], tuple[bytes, bytes]] = {}

    def _v2_template(self, status: str, valid: bool) -> tuple[bytes, bytes]:
        key = (status, valid)
        parts = self._v2_parts.get(key)
        if parts is None:
            metadata = {"TransformStatus": status, "TransformValid": "1" if valid else "0"}
            sample = Message(
                "TRANSFORM", self.name, TransformBody(np.eye(4)), 0.0, metadata, header_version=2
            )
            body = encode_message(sample)[HEADER_SIZE:]
            parts = self._v2_parts[key] = (body[:_EXT_SIZE], body[_EXT_SIZE + _CONTENT_SIZE :])
        return parts

    @staticmethod
    def content(matrix: np.ndarray) -> bytes:
        """The 12 float32 of the upper 3x4, column-major (openigtlink-plus.md §1.6)."""
        return matrix[:3, :4].astype(">f4").tobytes(order="F")

    def v1(self, content: bytes, timestamp: float) -> bytes:
        stamp = timestamp_to_wire(timestamp)
        return (
            _HEADER.pack(1, self._type_field, self._name_field, stamp, _CONTENT_SIZE, crc64(content))
            + content
        )

    def v2(self, content: bytes, timestamp: float, status: str, valid: bool) -> bytes:
        ext, meta = self._v2_template(status, valid)
        body = ext + content + meta
        return (
            _HEADER.pack(
                2, self._type_field, self._name_field, timestamp_to_wire(timestamp), len(body), crc64(body)
            )
            + body
        )
