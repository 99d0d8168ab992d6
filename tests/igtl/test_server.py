"""The asyncio server: streaming, header-version negotiation, keep-alive, GET_STATUS, commands."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from support import wait_until

from protocols.igtl import (
    CommandBody,
    CommandRequest,
    CommandResult,
    Message,
    QueryBody,
    StatusBody,
    StringBody,
    TransformBody,
    build_command_message,
    parse_command_reply,
    status_message,
    transform_message,
)
from protocols.igtl.server import ClientConnection

pytestmark = pytest.mark.timeout(20)

V2_HELLO = status_message(header_version=2, metadata={"dummy": "dummy"})


def _pose(x: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = [x, 2.0, 3.0]
    return m


async def test_broadcast_v1_until_client_speaks_v2(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory()
    peer = await connect_peer(server.port)
    await wait_until(lambda: len(server.clients) == 1)
    server.broadcast(transform_message("StylusToTracker", _pose(1.0), 1700000000.0))
    first = await peer.receive_until(lambda m: m.type == "TRANSFORM")
    assert first.header_version == 1 and first.metadata == {}
    await peer.send(V2_HELLO)
    await wait_until(lambda: server.clients[0].header_version == 2)
    server.broadcast(transform_message("StylusToTracker", _pose(2.0), 1700000000.0))
    second = await peer.receive_until(lambda m: m.type == "TRANSFORM")
    assert second.header_version == 2
    assert second.metadata == {"TransformStatus": "OK", "TransformValid": "1"}
    assert isinstance(second.body, TransformBody) and second.body.matrix[0, 3] == 2.0
    await peer.close()


async def test_broadcast_reaches_many_clients_each_at_its_version(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory()
    peers = [await connect_peer(server.port) for _ in range(5)]
    await peers[0].send(V2_HELLO)
    await wait_until(lambda: len(server.clients) == 5 and any(c.header_version == 2 for c in server.clients))
    server.broadcast(transform_message("AVeryLongTransformNameToReference", _pose(5.0), 10.0))
    received = [await p.receive_until(lambda m: m.type == "TRANSFORM") for p in peers]
    assert received[0].header_version == 2
    assert received[0].device_name == "AVeryLongTransformNa"
    assert received[0].metadata["IGTL_DEVICE_NAME"] == "AVeryLongTransformNameToReference"
    for msg in received[1:]:
        assert msg.header_version == 1 and msg.metadata == {} and msg.device_name == "AVeryLongTransformNa"
    for p in peers:
        await p.close()


async def test_keepalive_status_when_idle(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(keepalive_interval=0.1)
    peer = await connect_peer(server.port)
    loop = asyncio.get_running_loop()
    start = loop.time()
    keepalive = await peer.receive_until(lambda m: m.type == "STATUS", timeout=1.0)
    assert loop.time() - start < 1.0  # interval 0.1 s; slack for a loaded machine
    assert keepalive.header_version == 1 and keepalive.device_name == "" and keepalive.timestamp == 0.0
    assert keepalive.body == StatusBody(1)
    await peer.close()


async def test_get_status_answered_with_status_ok(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(keepalive_interval=10.0)
    peer = await connect_peer(server.port)
    await peer.send(Message("GET_STATUS", "", QueryBody()))
    reply = await peer.receive_until(lambda m: m.type == "STATUS", timeout=1.0)
    assert isinstance(reply.body, StatusBody) and reply.body.code == 1
    await peer.close()


async def test_on_connect_runs_before_messages_and_on_message_gets_data(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    events: list[str] = []

    async def on_connect(conn: ClientConnection) -> None:
        events.append("connect")
        conn.send(Message("STRING", "Welcome", StringBody("hello")))

    def on_message(conn: ClientConnection, msg: Message) -> None:
        events.append(f"{msg.type}:{msg.device_name}")

    server = await server_factory(on_connect=on_connect, on_message=on_message)
    peer = await connect_peer(server.port)
    welcome = await peer.receive_until(lambda m: m.type == "STRING")
    assert welcome.body == StringBody("hello")
    await peer.send(Message("TRANSFORM", "ToolToTracker", TransformBody(np.eye(4))))
    await peer.send(status_message())  # keep-alive: not passed on
    await peer.send(Message("STRING", "Note", StringBody("x")))
    await wait_until(lambda: len(events) >= 3)
    await asyncio.sleep(0.05)
    assert events == ["connect", "TRANSFORM:ToolToTracker", "STRING:Note"]
    await peer.close()


async def _echo_handler(request: CommandRequest, conn: ClientConnection) -> CommandResult:
    if request.name == "Fail":
        return CommandResult(False, "Command failed.", 'bad "input" <here>')
    if request.name == "Boom":
        raise RuntimeError("handler exploded")
    if request.name == "Slow":
        await asyncio.sleep(0.2)
    return CommandResult(True, f"{request.name} {dict(request.attributes)}", metadata={"Echo": request.name})


async def test_v3_command_reply(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    await peer.send(build_command_message("RequestChannelIds", {}, 7))
    reply = await peer.receive_until(lambda m: m.type == "RTS_COMMAND")
    assert reply.header_version == 2 and reply.device_name == "command"
    assert isinstance(reply.body, CommandBody)
    assert reply.body.command_id == 7 and reply.body.name == "RequestChannelIds"
    assert reply.metadata["Status"] == "SUCCESS" and reply.metadata["Echo"] == "RequestChannelIds"
    command_id, result = parse_command_reply(reply)
    assert command_id == 7 and result.ok and result.metadata == {"Echo": "RequestChannelIds"}
    await peer.close()


async def test_v3_failure_is_escaped_and_carries_error_metadata(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    await peer.send(build_command_message("Fail", {}, 3))
    reply = await peer.receive_until(lambda m: m.type == "RTS_COMMAND")
    assert isinstance(reply.body, CommandBody)
    assert reply.body.text == (
        '<CommandReply Name="Fail" Status="FAIL" Error="bad &quot;input&quot; &lt;here&gt;" '
        'Message="Command failed."></CommandReply>'
    )
    assert reply.metadata["Status"] == "FAIL"
    assert reply.metadata["Error"] == reply.metadata["ErrorMessage"] == 'bad "input" <here>'
    _, result = parse_command_reply(reply)
    assert not result.ok and result.error == 'bad "input" <here>'
    await peer.close()


async def test_handler_exception_becomes_fail_reply(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    await peer.send(build_command_message("Boom", {}, 4))
    _, result = parse_command_reply(await peer.receive_until(lambda m: m.type == "RTS_COMMAND"))
    assert not result.ok and "handler exploded" in result.error
    await peer.close()


async def test_legacy_command_reply(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    await peer.send(build_command_message("GetStatus", {"X": 'a"b'}, 12, legacy=True))
    reply = await peer.receive_until(lambda m: m.type == "STRING")
    assert reply.device_name == "ACK_12" and reply.header_version == 1
    assert isinstance(reply.body, StringBody)
    assert (
        reply.body.text
        == "<CommandReply Name=\"GetStatus\" Status=\"SUCCESS\" Message=\"GetStatus {'Name': 'GetStatus', 'X': 'a&quot;b'}\" />"
    )
    await peer.close()


async def test_legacy_uid_read_like_stoi_and_non_numeric(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    xml = '<Command Name="GetStatus" />'
    await peer.send(Message("STRING", "CMD_007", StringBody(xml)))
    assert (await peer.receive_until(lambda m: m.type == "STRING")).device_name == "ACK_7"
    await peer.send(Message("STRING", "cmd_12abc", StringBody(xml)))
    assert (await peer.receive_until(lambda m: m.type == "STRING")).device_name == "ACK_12"
    await peer.send(Message("STRING", "CMD_abc", StringBody(xml)))
    reply = await peer.receive_until(lambda m: m.type == "STRING")
    assert reply.device_name == "ACK"
    assert reply.body == StringBody(
        '<CommandReply Status="FAIL" Message="Malformed DeviceName. Expected CMD_cmdId (ex: CMD_001)" />'
    )
    await peer.close()


async def test_duplicate_ids_answered_once(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    calls: list[int] = []

    async def handler(request: CommandRequest, conn: ClientConnection) -> CommandResult:
        calls.append(request.command_id)
        return CommandResult(True, "ok")

    server = await server_factory(command_handler=handler)
    peer = await connect_peer(server.port)
    for command_id in (1, 1, 2, 1):
        await peer.send(build_command_message("GetStatus", {}, command_id))
    await peer.send(build_command_message("GetStatus", {}, 1, legacy=True))  # other namespace
    replies = [await peer.receive_until(lambda m: m.type in ("RTS_COMMAND", "STRING")) for _ in range(3)]
    assert [parse_command_reply(r)[0] for r in replies] == [1, 2, 1]
    assert [r.type for r in replies] == ["RTS_COMMAND", "RTS_COMMAND", "STRING"]
    with pytest.raises(TimeoutError):
        await peer.receive_until(lambda m: m.type in ("RTS_COMMAND", "STRING"), timeout=0.3)
    assert calls == [1, 2, 1]
    # An id falls out of the 10-entry memory after ten newer ones.
    for command_id in range(3, 13):
        await peer.send(build_command_message("GetStatus", {}, command_id))
    await peer.send(build_command_message("GetStatus", {}, 1))
    await wait_until(lambda: calls[-1] == 1 and len(calls) == 14)
    await peer.close()


@pytest.mark.parametrize(
    "xml",
    ["<Command Name=", "<Command />", '<Other Name="GetStatus" />', "not xml at all", ""],
)
async def test_malformed_command_gets_fail_reply_under_its_id(server_factory, connect_peer, xml: str) -> None:  # type: ignore[no-untyped-def]
    calls: list[str] = []

    async def handler(request: CommandRequest, conn: ClientConnection) -> CommandResult:
        calls.append(request.name)
        return CommandResult(True)

    server = await server_factory(command_handler=handler)
    peer = await connect_peer(server.port)
    await peer.send(Message("COMMAND", "command", CommandBody(41, "GetStatus", xml), header_version=2))
    reply = await peer.receive_until(lambda m: m.type == "RTS_COMMAND")
    command_id, result = parse_command_reply(reply)
    assert command_id == 41 and not result.ok and result.error
    await peer.send(Message("STRING", "CMD_42", StringBody(xml)))
    legacy = await peer.receive_until(lambda m: m.type == "STRING")
    assert legacy.device_name == "ACK_42"
    assert not parse_command_reply(legacy)[1].ok
    assert calls == []
    await peer.close()


async def test_v3_name_mismatch_fails(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    body = CommandBody(5, "GetStatus", '<Command Name="Reset" />')
    await peer.send(Message("COMMAND", "command", body, header_version=2))
    _, result = parse_command_reply(await peer.receive_until(lambda m: m.type == "RTS_COMMAND"))
    assert not result.ok and "does not match" in result.error
    body = CommandBody(6, "GetStatus", '<Command Name="getstatus" />')  # case-insensitive match
    await peer.send(Message("COMMAND", "command", body, header_version=2))
    _, result = parse_command_reply(await peer.receive_until(lambda m: m.type == "RTS_COMMAND"))
    assert result.ok
    await peer.close()


async def test_commands_of_one_client_run_in_order(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    peer = await connect_peer(server.port)
    await peer.send(build_command_message("Slow", {}, 1))
    await peer.send(build_command_message("Fast", {}, 2))
    first = await peer.receive_until(lambda m: m.type == "RTS_COMMAND")
    second = await peer.receive_until(lambda m: m.type == "RTS_COMMAND")
    assert [parse_command_reply(first)[0], parse_command_reply(second)[0]] == [1, 2]
    await peer.close()


async def test_reply_goes_only_to_the_sender(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(command_handler=_echo_handler)
    sender = await connect_peer(server.port)
    other = await connect_peer(server.port)
    await sender.send(build_command_message("GetStatus", {}, 9))
    await sender.receive_until(lambda m: m.type == "RTS_COMMAND")
    with pytest.raises(TimeoutError):
        await other.receive_until(lambda m: m.type == "RTS_COMMAND", timeout=0.3)
    await sender.close()
    await other.close()


async def test_broadcast_encodes_once_per_header_version(server_factory, connect_peer, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import protocols.igtl.server as server_module

    server = await server_factory(keepalive_interval=10.0)
    peers = [await connect_peer(server.port) for _ in range(5)]
    await wait_until(lambda: len(server.clients) == 5)
    for client in server.clients[:2]:
        client.header_version = 2
    calls: list[int] = []
    real_encode = server_module.encode_message

    def counting_encode(msg: Message) -> bytes:
        calls.append(msg.header_version)
        return real_encode(msg)

    monkeypatch.setattr(server_module, "encode_message", counting_encode)
    server.broadcast(transform_message("StylusToTracker", _pose(3.0), 5.0))
    assert sorted(calls) == [1, 2]
    for peer in peers:
        msg = await peer.receive_until(lambda m: m.type == "TRANSFORM")
        assert isinstance(msg.body, TransformBody) and msg.body.matrix[0, 3] == 3.0


async def test_send_adapts_to_the_client_header_version(server_factory, connect_peer) -> None:  # type: ignore[no-untyped-def]
    server = await server_factory(keepalive_interval=10.0)
    peer = await connect_peer(server.port)
    await wait_until(lambda: len(server.clients) == 1)
    conn = server.clients[0]
    conn.send(transform_message("ReferenceToRas", _pose(1.0), header_version=2))
    conn.send_stream(transform_message("StylusToTracker", _pose(2.0), header_version=2))
    first = await peer.receive_until(lambda m: m.device_name == "ReferenceToRas")
    second = await peer.receive_until(lambda m: m.device_name == "StylusToTracker")
    assert first.header_version == second.header_version == 1
    assert first.metadata == second.metadata == {}
