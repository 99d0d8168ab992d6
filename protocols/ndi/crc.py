"""CRC-16/ARC as used by the NDI Combined API (ndi-capi.md §2.1)."""

from __future__ import annotations


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_TABLE = _make_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC (poly 0x8005 reflected, init 0, no final XOR) of ``data``, continuing from ``crc``."""
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


def crc16_hex(data: bytes) -> bytes:
    """The CRC as the four upper-case hex digits that terminate ASCII commands and replies."""
    return b"%04X" % crc16(data)
