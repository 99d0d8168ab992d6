"""PHSR / PHRQ / PHINF replies and the .rom layout."""

from __future__ import annotations

import numpy as np
import pytest

from protocols.ndi import (
    MAIN_TYPE_POINTER,
    PHINF_BASIC,
    PHINF_MARKER_TYPE,
    PHINF_PART_NUMBER,
    PHINF_PORT_LOCATION,
    ROM_SIZE,
    NdiProtocolError,
    PortHandleInfo,
    ToolDefinition,
    build_rom,
    crc16,
    encode_phinf,
    encode_phsr,
    parse_phinf,
    parse_phrq,
    parse_phsr,
    parse_rom,
    phinf_text,
)


def test_phsr_round_trip_and_layout() -> None:
    entries = [(1, 0x031), (0x0A, 0x001)]
    frame = encode_phsr(entries)
    assert frame[:-5] == b"0201031" + b"0A001"
    assert frame[-5:-1] == b"%04X" % crc16(frame[:-5])
    assert parse_phsr(frame) == entries
    assert parse_phsr("00") == []
    for bad in ("", "0", "0101", "0101031X", "zz"):
        with pytest.raises(NdiProtocolError):
            parse_phsr(bad)


def test_phrq() -> None:
    assert parse_phrq("0A") == 10
    for bad in ("", "1", "0AB", "G1"):
        with pytest.raises(NdiProtocolError):
            parse_phrq(bad)


def test_phinf_basic_layout() -> None:
    info = PortHandleInfo(
        main_type=2, subtype=1, manufacturer="NAVREG", revision="001", serial="3A1B0002", port_status=0x31
    )
    text = phinf_text(info)
    assert len(text) == 33
    assert text == "02000001NAVREG      0013A1B000231"
    assert parse_phinf(text) == PortHandleInfo(
        main_type=2,
        switches=0,
        visible_leds=0,
        subtype=1,
        manufacturer="NAVREG",
        revision="001",
        serial="3A1B0002",
        port_status=0x31,
    )


def test_phinf_options_round_trip() -> None:
    option = PHINF_BASIC | PHINF_PART_NUMBER | PHINF_MARKER_TYPE | PHINF_PORT_LOCATION
    info = PortHandleInfo(
        main_type=1,
        switches=0,
        visible_leds=0,
        subtype=2,
        manufacturer="NAVREG",
        revision="002",
        serial="00000001",
        port_status=0x11,
        part_number="NAVREG-REF-1",
        marker_type=0x28,
        port_location="00000000010A00",
    )
    frame = encode_phinf(info, option)
    assert len(frame) == 33 + 20 + 2 + 14 + 5
    assert parse_phinf(frame, option) == info
    assert parse_phinf("UNOCCUPIED", option) == PortHandleInfo(occupied=False)
    with pytest.raises(NdiProtocolError):
        parse_phinf("02000001NAVREG", PHINF_BASIC)
    with pytest.raises(ValueError):
        phinf_text(PortHandleInfo(manufacturer="A" * 13))


def _definition() -> ToolDefinition:
    return ToolDefinition(
        markers=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 50.0], [0.0, 25.0, 100.0], [0.0, -25.0, 135.0]]),
        main_type=MAIN_TYPE_POINTER,
        subtype=1,
        min_markers=3,
        max_marker_error_mm=0.75,
        part_number="NAVREG-STY-1",
        manufacturer="NAVREG",
    )


def test_rom_round_trip_and_checksum() -> None:
    data = build_rom(_definition())
    assert len(data) == ROM_SIZE and data[:3] == b"NDI"
    assert int.from_bytes(data[4:6], "little") == sum(data[6:]) & 0xFFFF
    assert data[28] == 4 and data[15] == MAIN_TYPE_POINTER
    back = parse_rom(data)
    assert back == _definition()
    assert np.allclose(back.markers, _definition().markers)
    assert back.part_number == "NAVREG-STY-1" and back.manufacturer == "NAVREG"
    assert abs(back.max_marker_error_mm - 0.75) < 1e-6
    # An SROM image as ndicapi writes it (zero-padded to 1 KiB) parses the same.
    assert parse_rom(data + bytes(1024 - ROM_SIZE)) == back


def test_rom_rejects_bad_input() -> None:
    data = bytearray(build_rom(_definition()))
    with pytest.raises(NdiProtocolError, match="too short"):
        parse_rom(bytes(data[:700]))
    bad = bytearray(data)
    bad[0:3] = b"XYZ"
    with pytest.raises(NdiProtocolError, match="magic"):
        parse_rom(bytes(bad))
    bad = bytearray(data)
    bad[100] ^= 0xFF
    with pytest.raises(NdiProtocolError, match="checksum"):
        parse_rom(bytes(bad))
    bad = bytearray(data)
    bad[28] = 2
    bad[4:6] = (sum(bad[6:]) & 0xFFFF).to_bytes(2, "little")
    with pytest.raises(NdiProtocolError, match="marker count"):
        parse_rom(bytes(bad))
    with pytest.raises(ValueError):
        build_rom(ToolDefinition(markers=np.zeros((2, 3))))
    with pytest.raises(ValueError):
        build_rom(ToolDefinition(markers=np.zeros((4, 3)), part_number="X" * 21))
