"""Golden vectors from ndi-capi.md §2.1, §6 and §7, byte for byte in both directions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols.ndi import (
    PORT_TRACKED,
    BinaryReply,
    ErrorReply,
    HandleStatus,
    NdiCrcError,
    NdiDeviceError,
    NdiProtocolError,
    OkayReply,
    ResetReply,
    TextReply,
    ToolTransform,
    TrackingReply,
    WarningReply,
    build_command,
    comm_params,
    crc16,
    encode_bx,
    encode_tx,
    error_text,
    frame_delta,
    parse_bx,
    parse_comm_params,
    parse_command,
    parse_reply,
    parse_tx,
    pose_matrix,
    raise_for_reply,
    warning_text,
)

CRC_VECTORS = {
    b"OKAY": 0xA896,
    b"RESET": 0xBE6F,
    b"INIT:": 0xE3A5,
    b"VER:0": 0x65EE,
    b"GETINFO:Features.Firmware.Version": 0x0492,
    b"123456789": 0xBB3D,
    b"TSTART:": 0x5423,
    b"TSTOP:": 0x2C14,
    b"BX:0801": 0x00EC,
    b"TX:0801": 0xC19B,
    b"PHSR:01": 0xE03E,
    b"PHSR:02": 0xE17E,
    b"PHSR:03": 0x21BF,
    b"PHRQ:*********1****": 0xA4C1,
    b"COMM:50000": 0x0048,
    b"COMM:00000": 0x0084,
    b"PINIT:01": 0x31EA,
    b"PENA:01D": 0x6D3B,
    b"ERROR01": 0x6BC2,
    b"ERROR04": 0x6802,
    b"1": 0xD4C1,
    b"0": 0x1400,
}

TX_EXAMPLE = (
    b"0201+10000+00000+00000+00000+001234-005678-100000+01234000000310000002A\n"
    b"02MISSING000000310000002A\n0000C8DE\r"
)
BX_EXAMPLE = bytes.fromhex(
    "c4a537003b23"
    "02"
    "0101"
    + "0000803f"
    + "00000000" * 3
    + "a4704541"
    + "b81e63c2"
    + "00007ac4"
    + "24b9fc3d"
    + "31000000"
    + "2a000000"
    "0202" + "31000000" + "2a000000"
    "0000"
    "9c09"
)


@pytest.mark.parametrize(("data", "crc"), CRC_VECTORS.items())
def test_crc16_vectors(data: bytes, crc: int) -> None:
    assert crc16(data) == crc


def test_crc16_is_incremental_and_has_zero_residue() -> None:
    assert crc16(b"56789", crc16(b"1234")) == 0xBB3D
    head = BX_EXAMPLE[:4]
    assert crc16(head + crc16(head).to_bytes(2, "little")) == 0


def test_build_command_both_forms() -> None:
    assert build_command("INIT") == b"INIT:E3A5\r"
    assert build_command("PHSR", "01") == b"PHSR:01E03E\r"
    assert build_command("BX", "0801") == b"BX:080100EC\r"
    assert build_command("GETINFO", "Features.Firmware.Version") == b"GETINFO:Features.Firmware.Version0492\r"
    assert build_command("INIT", with_crc=False) == b"INIT \r"
    assert build_command("TX", "0801", with_crc=False) == b"TX 0801\r"
    with pytest.raises(ValueError):
        build_command("in it")
    with pytest.raises(ValueError):
        build_command("TX", "08\r01")


def test_parse_command_forms() -> None:
    c = parse_command(b"INIT:E3A5\r")
    assert (c.name, c.params, c.crc_ok) == ("INIT", "", True)
    c = parse_command(b"PHSR:01E03E\r")
    assert (c.name, c.params, c.crc_ok) == ("PHSR", "01", True)
    c = parse_command(b"PHSR:01e03e\r")
    assert c.crc_ok is True
    c = parse_command(b"PHSR:01E03F\r")
    assert (c.name, c.params, c.crc_ok) == ("PHSR", "01", False)
    c = parse_command(b"TX 0801\r")
    assert (c.name, c.params, c.crc_ok) == ("TX", "0801", None)
    c = parse_command(b"RESET\r")
    assert (c.name, c.params, c.crc_ok) == ("RESET", "", None)
    # scikit-surgery sends lower-case handles; the CRC covers the bytes as received.
    line = b"PINIT:0a"
    c = parse_command(line + b"%04X\r" % crc16(line))
    assert (c.name, c.params, c.crc_ok) == ("PINIT", "0a", True)
    for bad in (b"\r", b"123\r", b"INIT:E3\r", b"INIT#\r", b"PHSR:\xff\xffE03E\r"):
        with pytest.raises(NdiProtocolError):
            parse_command(bad)


def test_comm_params() -> None:
    assert comm_params(115200) == "50000"
    assert comm_params(9600) == "00000"
    assert comm_params(921600, handshake=True) == "60001"
    assert comm_params(230400) == "A0000"
    p = parse_comm_params("50000")
    assert (p.baud, p.data_bits, p.parity, p.stop_bits, p.handshake) == (115200, 8, "N", 1, False)
    assert parse_comm_params("60001").handshake
    assert parse_comm_params(comm_params(19200, 7, "E", 2)).parity == "E"
    with pytest.raises(ValueError):
        comm_params(12345)
    for bad in ("5000", "90000", "50300", "5000x"):
        with pytest.raises(NdiProtocolError):
            parse_comm_params(bad)


EXAMPLE = TrackingReply(
    tools=(
        ToolTransform(
            1, HandleStatus.VALID, (1.0, 0.0, 0.0, 0.0), (12.34, -56.78, -1000.0), 0.1234, 0x31, 0x2A
        ),
        ToolTransform(2, HandleStatus.MISSING, port_status=0x31, frame=0x2A),
    ),
    system_status=0,
)


def test_tx_worked_example_parse_and_encode() -> None:
    assert encode_tx(EXAMPLE) == TX_EXAMPLE
    assert parse_tx(TX_EXAMPLE) == EXAMPLE
    assert parse_tx(TX_EXAMPLE[:-5].decode()) == EXAMPLE


def test_bx_worked_example_parse_and_encode() -> None:
    assert len(BX_EXAMPLE) == 63
    assert encode_bx(EXAMPLE) == BX_EXAMPLE
    parsed = parse_bx(BX_EXAMPLE)
    t1, t2 = parsed.tools
    assert t1.status is HandleStatus.VALID and t1.quaternion == (1.0, 0.0, 0.0, 0.0)
    assert t1.translation is not None and t1.error is not None
    assert np.allclose(t1.translation, (12.34, -56.78, -1000.0), atol=1e-4)
    assert math.isclose(t1.error, 0.1234, abs_tol=1e-6)
    assert (t1.port_status, t1.frame) == (PORT_TRACKED, 0x2A)
    assert t2 == EXAMPLE.tools[1]
    assert parsed.system_status == 0


def test_bx_disabled_handle_is_two_bytes() -> None:
    reply = TrackingReply((ToolTransform(3, HandleStatus.DISABLED),), 0)
    frame = encode_bx(reply)
    assert len(frame) == 8 + 1 + 2 + 2
    assert parse_bx(frame) == reply


def test_tx_disabled_with_and_without_status() -> None:
    assert parse_tx("0103DISABLED\n0000").tools[0] == ToolTransform(3, HandleStatus.DISABLED)
    t = parse_tx("0103DISABLED000000110000000A\n0040")
    assert t.tools[0].port_status == 0x11 and t.tools[0].frame == 10 and t.system_status == 0x40


def test_tx_unoccupied_is_skipped() -> None:
    assert parse_tx("0201UNOCCUPIED\n02MISSING000000310000002A\n0000").tools == (EXAMPLE.tools[1],)


def test_tx_field_range_is_enforced() -> None:
    far = TrackingReply(
        (ToolTransform(1, HandleStatus.VALID, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -10000.0), 0.1, 0x31, 1),)
    )
    with pytest.raises(ValueError):
        encode_tx(far)
    with pytest.raises(ValueError):
        encode_tx(EXAMPLE, option=0x0002)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "02",
        "0201+10000+00000+00000+00000+001234-005678-100000+01234000000310000002A\n",
        "0101 10000+00000+00000+00000+001234-005678-100000+01234000000310000002A\n0000",
        "0101+10000+00000+00000+00000+001234-005678-100000+01234000000310000002A0000",
        "0101MISSING00000031000000ZZ\n0000",
        "01FFBOGUS\n0000",
        "0000000",
        "zz",
    ],
)
def test_tx_malformed_raises_protocol_error(text: str) -> None:
    with pytest.raises(NdiProtocolError):
        parse_tx(text)


def test_bx_corruptions() -> None:
    with pytest.raises(NdiCrcError):
        parse_bx(BX_EXAMPLE[:-1] + b"\x00")
    with pytest.raises(NdiCrcError):
        parse_bx(BX_EXAMPLE[:4] + b"\x00\x00" + BX_EXAMPLE[6:])
    with pytest.raises(NdiProtocolError):
        parse_bx(BX_EXAMPLE[:40])
    with pytest.raises(NdiProtocolError):
        parse_bx(b"ERROR0C" + b"%04X\r" % crc16(b"ERROR0C"))


def test_parse_reply_kinds() -> None:
    assert parse_reply(b"OKAYA896\r") == OkayReply()
    assert parse_reply(b"RESETBE6F\r") == ResetReply()
    err = parse_reply(b"ERROR016BC2\r")
    assert err == ErrorReply(1, "Invalid command")
    assert parse_reply(b"ERROR046802\r") == ErrorReply(4, error_text(4))
    w = parse_reply(b"WARNING02" + b"%04X\r" % crc16(b"WARNING02"))
    assert w == WarningReply(2, warning_text(2))
    assert parse_reply(b"1D4C1\r") == TextReply("1")
    assert isinstance(parse_reply(BX_EXAMPLE), BinaryReply)
    with pytest.raises(NdiDeviceError) as info:
        raise_for_reply(err)
    assert info.value.code == 1 and "Invalid command" in str(info.value)
    assert raise_for_reply(OkayReply()) == OkayReply()


@pytest.mark.parametrize("frame", [b"OKAYA897\r", b"OKAYa89\r", b"OKAYA896", b"AY\r", b"OK\xffYA896\r"])
def test_parse_reply_rejects(frame: bytes) -> None:
    with pytest.raises(NdiProtocolError):
        parse_reply(frame)


def test_error_texts() -> None:
    assert error_text(0x0C) == "Command is invalid while in the current mode"
    assert error_text(0x10) == "System not initialized"
    assert "0xEE" in error_text(0xEE)
    assert "unique geometry" in warning_text(2)


def test_frame_delta_wraps() -> None:
    assert frame_delta(10, 12) == 2
    assert frame_delta(12, 10) == -2
    assert frame_delta(0xFFFFFFFF, 0) == 1
    assert frame_delta(0xFFFFFFFE, 3) == 5
    assert frame_delta(3, 0xFFFFFFFE) == -5


def test_pose_matrix() -> None:
    m = pose_matrix(EXAMPLE.tools[0])
    assert m.dtype == np.float64 and m.shape == (4, 4)
    assert np.allclose(m, [[1, 0, 0, 12.34], [0, 1, 0, -56.78], [0, 0, 1, -1000.0], [0, 0, 0, 1]])
    # 90° about z: (cos45, 0, 0, sin45) maps x to y.
    s = math.sqrt(0.5)
    t = ToolTransform(1, HandleStatus.VALID, (s, 0.0, 0.0, s), (0.0, 0.0, 0.0), 0.0, 0x31, 0)
    assert np.allclose(pose_matrix(t)[:3, :3] @ [1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError):
        pose_matrix(EXAMPLE.tools[1])


def test_tool_transform_validates() -> None:
    with pytest.raises(ValueError):
        ToolTransform(1, HandleStatus.VALID)
    with pytest.raises(ValueError):
        ToolTransform(1, HandleStatus.MISSING, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError):
        ToolTransform(256, HandleStatus.MISSING)


@given(st.binary(max_size=600), st.integers(min_value=0, max_value=0xFFFF))
def test_fast_crc16_equals_the_reference_table(data: bytes, start: int) -> None:
    from protocols.ndi.crc import crc16_pure

    assert crc16(data, start) == crc16_pure(data, start)
