"""CRC-16/ARC as used by the NDI Combined API (ndi-capi.md §2.1)."""

from __future__ import annotations

import logging
from collections.abc import Callable

CHECK_VALUE = 0xBB3D  # CRC-16/ARC of b"123456789"


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_TABLE = _make_table()


def crc16_pure(data: bytes, crc: int = 0) -> int:
    """Table-driven reference implementation (always available)."""
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


def _select_implementation() -> Callable[[bytes, int], int]:
    try:
        import crcmod
        import crcmod._crcfunext  # noqa: F401  # the C extension; without it crcmod is pure Python too
    except ImportError:  # pragma: no cover - depends on the environment
        logging.getLogger(__name__).warning("crcmod's C extension is missing: CRC in pure Python (slow)")
        return crc16_pure
    fast = crcmod.mkCrcFun(0x18005, initCrc=0, rev=True, xorOut=0)
    if fast(b"123456789") != CHECK_VALUE:  # pragma: no cover - defensive
        return crc16_pure
    return lambda data, crc: int(fast(data, crc))


_crc16_impl = _select_implementation()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC (poly 0x8005 reflected, init 0, no final XOR) of ``data``, continuing from ``crc``."""
    return _crc16_impl(bytes(data), crc)


def crc16_hex(data: bytes) -> bytes:
    """The CRC as the four upper-case hex digits that terminate ASCII commands and replies."""
    return b"%04X" % crc16(data)
