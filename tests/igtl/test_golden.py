"""Golden vectors of openigtlink-plus.md §1.9 (made with the C++ library), byte for byte."""

from __future__ import annotations

import numpy as np
import pytest

from protocols.igtl import (
    CommandBody,
    CommandRequest,
    CommandResult,
    Message,
    PointBody,
    PointElement,
    StatusBody,
    StringBody,
    TransformBody,
    build_reply,
    crc64,
    decode_message,
    encode_message,
    status_message,
    transform_message,
)
from protocols.igtl.crc64 import crc64_pure

TIMESTAMP = 1700000000.5
MATRIX_HEX = "3f800000 00000000 00000000 00000000 3f800000 00000000 00000000 00000000 3f800000 41280000 c1a20000 43960000"


def _matrix() -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = [10.5, -20.25, 300.0]
    return m


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def _body_size_and_crc(data: bytes) -> tuple[int, str]:
    return int.from_bytes(data[42:50], "big"), data[50:58].hex()


def test_crc64_check_value() -> None:
    assert crc64(b"123456789") == 0x6C40DF5F0B497347
    assert crc64_pure(b"123456789") == 0x6C40DF5F0B497347
    assert crc64(b"") == 0


def test_fast_and_pure_crc_agree() -> None:
    data = bytes(range(256)) * 7 + b"\xff\x00"
    assert crc64(data) == crc64_pure(data)


def test_v1_transform_exact_bytes() -> None:
    expected = _hex(
        "0001 5452414e53464f524d000000 5374796c7573546f547261636b6572 0000000000 6553f10080000000 "
        "0000000000000030 0169ecc2d6bf80e8" + MATRIX_HEX
    )
    msg = Message("TRANSFORM", "StylusToTracker", TransformBody(_matrix()), TIMESTAMP)
    assert encode_message(msg) == expected
    decoded = decode_message(expected)
    assert decoded.type == "TRANSFORM" and decoded.device_name == "StylusToTracker"
    assert decoded.timestamp == TIMESTAMP
    assert decoded.header_version == 1 and decoded.metadata == {}
    assert isinstance(decoded.body, TransformBody)
    np.testing.assert_array_equal(decoded.body.matrix, _matrix())


def test_v2_transform_exact_bytes() -> None:
    expected = (
        _hex(
            "0002 5452414e53464f524d000000 5374796c7573546970546f5265666572656e6365 6553f10080000000 "
            "000000000000006e 1372adc551ec0cbe 000c 0012 00000020 00000000" + MATRIX_HEX
        )
        + _hex("0002 000f 0003 00000002 000e 0003 00000001")
        + b"TransformStatusOKTransformValid1"
    )
    assert len(expected) == 168
    msg = transform_message("StylusTipToReference", _matrix(), TIMESTAMP, header_version=2)
    assert encode_message(msg) == expected
    decoded = decode_message(expected)
    assert decoded.device_name == "StylusTipToReference"
    assert decoded.metadata == {"TransformStatus": "OK", "TransformValid": "1"}
    assert decoded.header_version == 2
    assert isinstance(decoded.body, TransformBody)
    np.testing.assert_array_equal(decoded.body.matrix, _matrix())


def test_v1_string_cmd() -> None:
    text = '<Command Name="RequestChannelIds" />'
    data = encode_message(Message("STRING", "CMD_1", StringBody(text)))
    assert _body_size_and_crc(data) == (40, "79f28046b2a2f3b5")
    assert data[58:62] == _hex("0003 0024")
    assert decode_message(data).body == StringBody(text)


def test_v1_status_keepalive() -> None:
    data = encode_message(status_message())
    assert _body_size_and_crc(data) == (31, "4eb66a467286afa6")
    assert data[:2] == b"\x00\x01" and data[14:34] == bytes(20) and data[34:42] == bytes(8)
    assert data[58:] == b"\x00\x01" + bytes(8) + bytes(20) + b"\x00"
    assert decode_message(data).body == StatusBody(1)


def test_v2_command() -> None:
    text = '<Command Name="RequestChannelIds" />'
    msg = Message("COMMAND", "command", CommandBody(1, "RequestChannelIds", text), header_version=2)
    data = encode_message(msg)
    assert _body_size_and_crc(data) == (188, "db34834050449c90")
    assert data[58:70] == _hex("000c 0002 00000000 00000000")
    assert data[-2:] == b"\x00\x00"
    decoded = decode_message(data)
    assert decoded.body == CommandBody(1, "RequestChannelIds", text)
    assert decoded.metadata == {}


def test_v1_string_ack() -> None:
    plus_reply = Message(
        "STRING", "ACK_1", StringBody('<CommandReply Status="SUCCESS" Message="TrackerStream" />')
    )
    assert _body_size_and_crc(encode_message(plus_reply)) == (61, "d934c0ac5f699513")


def test_legacy_reply_is_plus_reply_with_the_contract_name() -> None:
    request = CommandRequest("RequestChannelIds", {}, "", 1, True, "CMD_1")
    reply = build_reply(request, CommandResult(True, "TrackerStream"))
    assert reply.device_name == "ACK_1"
    assert reply.body == StringBody(
        '<CommandReply Name="RequestChannelIds" Status="SUCCESS" Message="TrackerStream" />'
    )


def test_v2_rts_command() -> None:
    request = CommandRequest("RequestChannelIds", {}, "", 1, False, "command")
    result = CommandResult(True, "TrackerStream", metadata={"TrackerStream": "TrackerStream"})
    data = encode_message(build_reply(request, result, header_version=2))
    assert _body_size_and_crc(data) == (330, "e37dc03c76edb578")
    assert data[58:70] == _hex("000c 001a 0000003b 00000000")
    decoded = decode_message(data)
    assert isinstance(decoded.body, CommandBody)
    assert decoded.body.text == (
        '<CommandReply Name="RequestChannelIds" Status="SUCCESS" Message="TrackerStream"></CommandReply>'
    )
    assert decoded.metadata == {
        "Message": "TrackerStream",
        "Status": "SUCCESS",
        "TrackerStream": "TrackerStream",
    }


def test_v1_point() -> None:
    element = PointElement("F-1", (1.0, 2.0, 3.0), "Unselected", (0xE6, 0xE6, 0x4D, 0xFF), 0.0)
    data = encode_message(Message("POINT", "F", PointBody((element,))))
    assert _body_size_and_crc(data) == (136, "6e3dafc26707e016")
    assert decode_message(data).body == PointBody((element,))


@pytest.mark.parametrize(
    ("seconds", "wire"),
    [(1700000000.5, 0x6553F10080000000), (0.0, 0), (1.25, (1 << 32) | 0x40000000)],
)
def test_timestamp_32_32(seconds: float, wire: int) -> None:
    from protocols.igtl import timestamp_from_wire, timestamp_to_wire

    assert timestamp_to_wire(seconds) == wire
    assert timestamp_from_wire(wire) == seconds
