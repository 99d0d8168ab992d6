"""Command framing (host → device) and COMM parameters (ndi-capi.md §1, §2)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from .crc import crc16_hex
from .errors import NdiProtocolError

_NAME = re.compile(rb"[A-Z][A-Z0-9]*")


@dataclass(frozen=True)
class ParsedCommand:
    """One received command line. ``crc_ok`` is None for the space form (no CRC)."""

    name: str
    params: str
    crc_ok: bool | None


def build_command(name: str, params: str = "", *, with_crc: bool = True) -> bytes:
    """``NAME:params<CRC4>\\r`` (colon form) or ``NAME params\\r`` (space form, no CRC)."""
    if not _NAME.fullmatch(name.encode("ascii", "replace")):
        raise ValueError(f"invalid command name {name!r}")
    if any(c in params for c in "\r\n") or not params.isascii():
        raise ValueError(f"invalid command parameters {params!r}")
    if with_crc:
        body = f"{name}:{params}".encode("ascii")
        return body + crc16_hex(body) + b"\r"
    return f"{name} {params}\r".encode("ascii")


def parse_command(line: bytes) -> ParsedCommand:
    """Parse one command line (with or without its trailing CR).

    Colon form: the last 4 characters are the CRC of everything before them (``:`` included), compared
    numerically so lower-case hex is accepted. A bare ``NAME\\r`` is accepted as the space form.
    """
    if line.endswith(b"\r"):
        line = line[:-1]
    m = _NAME.match(line)
    if m is None:
        raise NdiProtocolError(f"no command name in {line[:20]!r}")
    name = m.group().decode("ascii")
    rest = line[m.end() :]
    try:
        text = rest.decode("ascii")
    except UnicodeDecodeError as exc:
        raise NdiProtocolError(f"non-ASCII bytes in command {name}") from exc
    if rest.startswith(b":"):
        if len(rest) < 5:
            raise NdiProtocolError(f"command {name}: colon form without a 4-digit CRC")
        crc_text = text[-4:]
        try:
            crc_value = int(crc_text, 16)
        except ValueError:
            return ParsedCommand(name, text[1:-4], False)
        expected = int(crc16_hex(line[:-4]), 16)
        return ParsedCommand(name, text[1:-4], crc_value == expected)
    if rest.startswith(b" "):
        return ParsedCommand(name, text[1:], None)
    if rest == b"":
        return ParsedCommand(name, "", None)
    raise NdiProtocolError(f"command {name}: expected ':' or ' ' after the name, got {rest[:1]!r}")


# COMM digit 1 (baud) — ndi-capi.md §1.
BAUD_CODES: dict[int, str] = {
    9600: "0",
    14400: "1",
    19200: "2",
    38400: "3",
    57600: "4",
    115200: "5",
    921600: "6",
    1228739: "7",
    230400: "A",
}
_CODE_BAUD = {v: k for k, v in BAUD_CODES.items()}


@dataclass(frozen=True)
class CommParams:
    baud: int
    data_bits: int = 8
    parity: str = "N"  # N, O or E
    stop_bits: int = 1
    handshake: bool = False


def comm_params(
    baud: int, data_bits: int = 8, parity: str = "N", stop_bits: int = 1, handshake: bool = False
) -> str:
    """COMM parameter string ``BDPSH``: ``comm_params(115200) == "50000"``."""
    if baud not in BAUD_CODES:
        raise ValueError(f"baud {baud} not supported by the Combined API (one of {sorted(BAUD_CODES)})")
    if data_bits not in (7, 8) or parity not in ("N", "O", "E") or stop_bits not in (1, 2):
        raise ValueError(f"unsupported format {data_bits}{parity}{stop_bits}")
    return (
        BAUD_CODES[baud]
        + ("0" if data_bits == 8 else "1")
        + "NOE".index(parity).__str__()
        + ("0" if stop_bits == 1 else "1")
        + ("1" if handshake else "0")
    )


def parse_comm_params(params: str) -> CommParams:
    """Inverse of :func:`comm_params`; raises NdiProtocolError on a malformed parameter string."""
    p = params.upper()
    if (
        len(p) != 5
        or p[0] not in _CODE_BAUD
        or p[1] not in "01"
        or p[2] not in "012"
        or p[3] not in "01"
        or p[4] not in "01"
    ):
        raise NdiProtocolError(f"invalid COMM parameters {params!r}")
    return CommParams(
        baud=_CODE_BAUD[p[0]],
        data_bits=8 if p[1] == "0" else 7,
        parity="NOE"[int(p[2])],
        stop_bits=1 if p[3] == "0" else 2,
        handshake=p[4] == "1",
    )
