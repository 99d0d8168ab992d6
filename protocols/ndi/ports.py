"""Port-handle replies: PHSR, PHRQ and PHINF (ndi-capi.md §4, §4.2, §8.3)."""

from __future__ import annotations

from dataclasses import dataclass

from .errors import NdiProtocolError
from .replies import TextReply, frame_reply, parse_reply

# PHSR modes (§4).
PHSR_ALL = 0x00
PHSR_TO_FREE = 0x01
PHSR_NOT_INITIALIZED = 0x02
PHSR_NOT_ENABLED = 0x03
PHSR_ENABLED = 0x04

# PHINF reply option bits (§4.2) and the width of each field.
PHINF_BASIC = 0x0001
PHINF_CURRENT_TEST = 0x0002
PHINF_PART_NUMBER = 0x0004
PHINF_ACCESSORIES = 0x0008
PHINF_MARKER_TYPE = 0x0010
PHINF_PORT_LOCATION = 0x0020
PHINF_GPIO = 0x0040
_PHINF_WIDTHS = {
    PHINF_BASIC: 33,
    PHINF_CURRENT_TEST: 8,
    PHINF_PART_NUMBER: 20,
    PHINF_ACCESSORIES: 2,
    PHINF_MARKER_TYPE: 2,
    PHINF_PORT_LOCATION: 14,
    PHINF_GPIO: 2,
}
_PHINF_ALL = sum(_PHINF_WIDTHS)


def _text_of(reply: str | bytes) -> str:
    if isinstance(reply, bytes | bytearray):
        parsed = parse_reply(bytes(reply))
        if not isinstance(parsed, TextReply):
            raise NdiProtocolError(f"expected a text reply, got {parsed!r}")
        return parsed.text
    return reply


def _hex(s: str, what: str) -> int:
    if not s or not all(c in "0123456789abcdefABCDEF" for c in s):
        raise NdiProtocolError(f"{what} is not hex: {s!r}")
    return int(s, 16)


def parse_phsr(reply: str | bytes) -> list[tuple[int, int]]:
    """``NN`` + NN × (``HH`` handle + ``SSS`` status) → [(handle, status), ...]."""
    text = _text_of(reply)
    if len(text) < 2:
        raise NdiProtocolError(f"PHSR reply too short: {text!r}")
    count = _hex(text[:2], "PHSR handle count")
    if len(text) != 2 + 5 * count:
        raise NdiProtocolError(
            f"PHSR reply for {count} handles must be {2 + 5 * count} chars, got {len(text)}"
        )
    return [
        (_hex(text[i : i + 2], "PHSR handle"), _hex(text[i + 2 : i + 5], "PHSR status"))
        for i in range(2, len(text), 5)
    ]


def phsr_text(entries: list[tuple[int, int]]) -> str:
    if len(entries) > 0xFF:
        raise ValueError("too many handles")
    for handle, status in entries:
        if not 0 <= handle <= 0xFF or not 0 <= status <= 0xFFF:
            raise ValueError(f"PHSR entry ({handle}, {status}) out of range")
    return f"{len(entries):02X}" + "".join(f"{h:02X}{s:03X}" for h, s in entries)


def encode_phsr(entries: list[tuple[int, int]]) -> bytes:
    return frame_reply(phsr_text(entries))


def parse_phrq(reply: str | bytes) -> int:
    """The new port handle in a PHRQ reply."""
    text = _text_of(reply)
    if len(text) != 2:
        raise NdiProtocolError(f"PHRQ reply must be a 2-hex handle, got {text!r}")
    return _hex(text, "PHRQ handle")


@dataclass(frozen=True)
class PortHandleInfo:
    """PHINF fields; those not requested by the reply option are None. ``occupied`` is False for
    an ``UNOCCUPIED`` reply, in which case every other field is None."""

    occupied: bool = True
    main_type: int | None = None
    switches: int | None = None
    visible_leds: int | None = None
    subtype: int | None = None
    manufacturer: str | None = None
    revision: str | None = None
    serial: str | None = None
    port_status: int | None = None
    current_test: str | None = None
    part_number: str | None = None
    accessories: int | None = None
    marker_type: int | None = None
    port_location: str | None = None
    gpio: int | None = None


def parse_phinf(reply: str | bytes, option: int = PHINF_BASIC) -> PortHandleInfo:
    text = _text_of(reply)
    if option & ~_PHINF_ALL or option == 0:
        raise ValueError(f"PHINF reply option 0x{option:04X} not supported")
    if text == "UNOCCUPIED":
        return PortHandleInfo(occupied=False)
    expected = sum(w for bit, w in _PHINF_WIDTHS.items() if option & bit)
    if len(text) != expected:
        raise NdiProtocolError(
            f"PHINF reply for option {option:04X} must be {expected} chars, got {len(text)}"
        )
    fields: dict[str, object] = {}
    pos = 0
    for bit, width in _PHINF_WIDTHS.items():
        if not option & bit:
            continue
        s = text[pos : pos + width]
        pos += width
        if bit == PHINF_BASIC:
            fields.update(
                main_type=_hex(s[0:2], "PHINF main type"),
                switches=_hex(s[2], "PHINF switch count"),
                visible_leds=_hex(s[3], "PHINF LED count"),
                subtype=_hex(s[6:8], "PHINF subtype"),
                manufacturer=s[8:20].rstrip(),
                revision=s[20:23],
                serial=s[23:31],
                port_status=_hex(s[31:33], "PHINF port status"),
            )
        elif bit == PHINF_CURRENT_TEST:
            fields["current_test"] = s
        elif bit == PHINF_PART_NUMBER:
            fields["part_number"] = s.rstrip()
        elif bit == PHINF_ACCESSORIES:
            fields["accessories"] = _hex(s, "PHINF accessories")
        elif bit == PHINF_MARKER_TYPE:
            fields["marker_type"] = _hex(s, "PHINF marker type")
        elif bit == PHINF_PORT_LOCATION:
            fields["port_location"] = s
        elif bit == PHINF_GPIO:
            fields["gpio"] = _hex(s, "PHINF GPIO")
    return PortHandleInfo(**fields)  # type: ignore[arg-type]


def _fixed(value: str | None, width: int, what: str, default: str) -> str:
    s = default if value is None else value
    if len(s) > width or not s.isascii() or "\r" in s or "\n" in s:
        raise ValueError(f"PHINF {what} {s!r} does not fit {width} ASCII chars")
    return s.ljust(width)


def phinf_text(info: PortHandleInfo, option: int = PHINF_BASIC) -> str:
    if option & ~_PHINF_ALL or option == 0:
        raise ValueError(f"PHINF reply option 0x{option:04X} not supported")
    if not info.occupied:
        return "UNOCCUPIED"
    out = []
    for bit in _PHINF_WIDTHS:
        if not option & bit:
            continue
        if bit == PHINF_BASIC:
            out.append(
                f"{info.main_type or 0:02X}{info.switches or 0:X}{info.visible_leds or 0:X}00{info.subtype or 0:02X}"
                + _fixed(info.manufacturer, 12, "manufacturer", "")
                + _fixed(info.revision, 3, "revision", "000")
                + _fixed(info.serial, 8, "serial", "00000000")
                + f"{(info.port_status or 0) & 0xFF:02X}"
            )
        elif bit == PHINF_CURRENT_TEST:
            out.append(_fixed(info.current_test, 8, "current test", "00000000"))
        elif bit == PHINF_PART_NUMBER:
            out.append(_fixed(info.part_number, 20, "part number", ""))
        elif bit == PHINF_ACCESSORIES:
            out.append(f"{(info.accessories or 0) & 0xFF:02X}")
        elif bit == PHINF_MARKER_TYPE:
            out.append(f"{(info.marker_type or 0) & 0xFF:02X}")
        elif bit == PHINF_PORT_LOCATION:
            out.append(_fixed(info.port_location, 14, "port location", "00000000000000"))
        elif bit == PHINF_GPIO:
            out.append(f"{(info.gpio or 0) & 0xFF:02X}")
    return "".join(out)


def encode_phinf(info: PortHandleInfo, option: int = PHINF_BASIC) -> bytes:
    return frame_reply(phinf_text(info, option))
