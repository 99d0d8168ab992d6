"""The PLUS command protocol as pure functions: requests, replies, escaping, parsing (openigtlink-plus.md §3)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.igtl import (
    CommandBody,
    CommandRequest,
    CommandResult,
    IgtlError,
    Message,
    StringBody,
    build_command_message,
    build_reply,
    decode_message,
    encode_message,
    parse_command_reply,
    parse_command_request,
)
from protocols.igtl.commands import CommandParseError, DuplicateFilter, is_command_message, legacy_command_id

xml_text = st.text(
    st.characters(blacklist_categories=["Cs"], blacklist_characters="\x00\ufffe\uffff").filter(
        lambda c: c in "\t\n\r" or ord(c) >= 0x20
    ),
    max_size=30,
)
attribute_names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,10}", fullmatch=True).filter(lambda n: n != "Name")


@settings(max_examples=80, deadline=None)
@given(
    st.from_regex(r"[A-Za-z][A-Za-z0-9]{0,20}", fullmatch=True),
    st.dictionaries(attribute_names, xml_text, max_size=4),
    st.integers(0, 2**31 - 1),
    st.booleans(),
)
def test_request_round_trip(name: str, attributes: dict[str, str], command_id: int, legacy: bool) -> None:
    msg = decode_message(encode_message(build_command_message(name, attributes, command_id, legacy)))
    assert is_command_message(msg)
    request = parse_command_request(msg)
    assert request.name == name and request.command_id == command_id and request.legacy == legacy
    assert dict(request.attributes) == {"Name": name, **attributes}
    assert request.device_name == (f"CMD_{command_id}" if legacy else "command")
    if not legacy:
        assert msg.type == "COMMAND" and msg.header_version == 2


@settings(max_examples=80, deadline=None)
@given(
    st.booleans(), xml_text, xml_text, st.dictionaries(attribute_names, xml_text, max_size=3), st.booleans()
)
def test_reply_round_trip(ok: bool, message: str, error: str, metadata: dict[str, str], legacy: bool) -> None:
    request = CommandRequest("Do", {}, "", 17, legacy, "CMD_17" if legacy else "command")
    result = CommandResult(ok, message, "" if ok else error, metadata)
    reply = decode_message(encode_message(build_reply(request, result, header_version=2)))
    command_id, parsed = parse_command_reply(reply)
    assert command_id == 17 and parsed.ok == ok
    if legacy:
        assert reply.type == "STRING" and reply.device_name == "ACK_17"
        assert parsed.message == (message if (ok or message) else error)
    else:
        assert reply.type == "RTS_COMMAND" and reply.device_name == "command"
        assert parsed.message == message
        assert parsed.metadata == {
            k: v for k, v in metadata.items() if k not in ("Status", "Message", "Error")
        }
        assert reply.metadata["Status"] == ("SUCCESS" if ok else "FAIL")
        if not ok:
            assert parsed.error == error == reply.metadata["ErrorMessage"]


def test_non_ascii_reply_uses_utf8() -> None:
    request = CommandRequest("Do", {}, "", 1, False, "command")
    reply = build_reply(request, CommandResult(True, "Fläche 3 mm²"))
    assert isinstance(reply.body, CommandBody) and reply.body.encoding == 106
    assert reply.metadata["Message"] == "Fläche 3 mm²"
    assert parse_command_reply(decode_message(encode_message(reply)))[1].message == "Fläche 3 mm²"


def test_unescaped_plus_reply_falls_back_to_metadata() -> None:
    """PlusServer writes v3 reply content without escaping; the metadata is still usable."""
    body = CommandBody(
        3, "X", '<CommandReply Name="X" Status="SUCCESS" Message="a "quoted" word"></CommandReply>'
    )
    msg = Message(
        "RTS_COMMAND", "command", body, metadata={"Status": "SUCCESS", "Message": 'a "quoted" word'}
    )
    assert parse_command_reply(msg) == (3, CommandResult(True, 'a "quoted" word'))
    with pytest.raises(IgtlError):
        parse_command_reply(Message("RTS_COMMAND", "command", body))


def test_status_must_agree_in_xml_and_metadata() -> None:
    body = CommandBody(3, "X", '<CommandReply Name="X" Status="SUCCESS" Message=""></CommandReply>')
    msg = Message("RTS_COMMAND", "command", body, metadata={"Status": "FAIL"}, header_version=2)
    assert not parse_command_reply(msg)[1].ok


@pytest.mark.parametrize(
    ("device", "expected"),
    [
        ("CMD_1", 1),
        ("CMD_007", 7),
        ("cmd_12abc", 12),
        ("CMD_-3", -3),
        ("CMD_ 5", 5),
        ("CMD_abc", None),
        ("CMD", None),
    ],
)
def test_legacy_uid_like_stoi(device: str, expected: int | None) -> None:
    assert legacy_command_id(device) == expected


def test_command_detection() -> None:
    assert is_command_message(Message("STRING", "CMD_1", StringBody("")))
    assert is_command_message(Message("STRING", "cmd", StringBody("")))
    assert not is_command_message(Message("STRING", "CMDX_1", StringBody("")))
    assert not is_command_message(Message("STRING", "ACK_1", StringBody("")))


def test_malformed_requests_carry_a_fail_reply() -> None:
    with pytest.raises(CommandParseError) as info:
        parse_command_request(Message("STRING", "CMD_9", StringBody("<Command")))
    assert info.value.key == (True, 9)
    assert info.value.reply.device_name == "ACK_9"
    assert not parse_command_reply(info.value.reply)[1].ok
    with pytest.raises(CommandParseError) as info:
        parse_command_request(Message("STRING", "CMD_x", StringBody('<Command Name="A" />')))
    assert info.value.key is None and info.value.reply.device_name == "ACK"
    with pytest.raises(IgtlError):
        parse_command_request(Message("STRING", "Note", StringBody("")))


def test_billion_laughs_is_refused() -> None:
    bomb = '<?xml version="1.0"?><!DOCTYPE l [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;">]><Command Name="&b;"/>'
    with pytest.raises(CommandParseError):
        parse_command_request(Message("COMMAND", "command", CommandBody(1, "X", bomb), header_version=2))


def test_build_rejects_bad_names_and_text() -> None:
    with pytest.raises(IgtlError):
        build_command_message("X", {"bad name": "v"})
    with pytest.raises(IgtlError):
        build_command_message("X", {"A": "bell\x07"})


def test_duplicate_filter_remembers_ten() -> None:
    seen = DuplicateFilter()
    assert not seen.seen(False, 1) and seen.seen(False, 1)
    assert not seen.seen(True, 1)  # legacy ids are a separate namespace
    for command_id in range(2, 11):
        assert not seen.seen(False, command_id)
    assert not seen.seen(False, 1)  # pushed out by ten newer ids
