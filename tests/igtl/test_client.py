"""The reconnecting client: v2 hello, requests, reconnect with back-off after a server restart."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from support import wait_until

from protocols.igtl import (
    CommandRequest,
    CommandResult,
    IgtlConnectionError,
    Message,
    StatusBody,
    TransformBody,
    build_command_message,
    parse_command_reply,
    transform_message,
)
from protocols.igtl.client import IgtlClient
from protocols.igtl.server import ClientConnection, IgtlServer

pytestmark = pytest.mark.timeout(30)


async def _handler(request: CommandRequest, conn: ClientConnection) -> CommandResult:
    return CommandResult(
        request.name != "Fail", f"did {request.name}", "no" if request.name == "Fail" else ""
    )


async def test_hello_upgrades_client_to_v2_and_stream_arrives() -> None:
    received: list[Message] = []
    seen_on_server: list[Message] = []
    async with IgtlServer(port=0, on_message=lambda c, m: seen_on_server.append(m)) as server:
        client = IgtlClient("127.0.0.1", server.port, on_message=received.append)
        async with client:
            await client.wait_connected(2.0)
            await wait_until(lambda: bool(server.clients) and server.clients[0].header_version == 2)
            server.broadcast(transform_message("StylusToTracker", np.eye(4), 1.5))
            await wait_until(lambda: any(m.type == "TRANSFORM" for m in received))
            transform = next(m for m in received if m.type == "TRANSFORM")
            assert transform.metadata["TransformValid"] == "1"
            await client.send(Message("TRANSFORM", "PointerToRas", TransformBody(np.eye(4))))
            await wait_until(lambda: len(seen_on_server) == 1)
            assert seen_on_server[0].device_name == "PointerToRas"


async def test_no_hello_stays_v1() -> None:
    async with IgtlServer(port=0) as server:  # noqa: SIM117 - the client needs server.port
        async with IgtlClient("127.0.0.1", server.port, send_v2_hello=False) as client:
            await client.wait_connected(2.0)
            await wait_until(lambda: bool(server.clients))
            await asyncio.sleep(0.1)
            assert server.clients[0].header_version == 1


async def test_request_v3_and_legacy() -> None:
    async with IgtlServer(port=0, command_handler=_handler) as server:  # noqa: SIM117
        async with IgtlClient("127.0.0.1", server.port) as client:
            await client.wait_connected(2.0)
            reply = await client.request(build_command_message("GetStatus", {}, 1), timeout=2.0)
            assert reply.type == "RTS_COMMAND"
            assert parse_command_reply(reply) == (1, CommandResult(True, "did GetStatus"))
            reply = await client.request(build_command_message("Fail", {}, 2, legacy=True), timeout=2.0)
            assert reply.device_name == "ACK_2"
            command_id, result = parse_command_reply(reply)
            assert command_id == 2 and not result.ok


async def test_request_times_out_without_reply() -> None:
    async with IgtlServer(port=0) as server:  # noqa: SIM117 - no command handler: unanswered
        async with IgtlClient("127.0.0.1", server.port) as client:
            await client.wait_connected(2.0)
            with pytest.raises(TimeoutError):
                await client.request(build_command_message("GetStatus", {}, 1), timeout=0.2)


async def test_send_when_disconnected_raises() -> None:
    client = IgtlClient("127.0.0.1", 1, backoff_initial=0.05, backoff_max=0.1)
    with pytest.raises(IgtlConnectionError):
        await client.send(Message("STATUS", "", StatusBody(1)))
    with pytest.raises(TimeoutError):
        await client.wait_connected(0.05)


async def test_reconnects_with_capped_backoff_after_server_restart() -> None:
    events: list[str] = []
    server = IgtlServer(port=0)
    await server.start()
    port = server.port
    client = IgtlClient(
        "127.0.0.1",
        port,
        backoff_initial=0.05,
        backoff_max=0.2,
        on_connect=lambda: events.append("up"),
        on_disconnect=lambda: events.append("down"),
    )
    await client.start()
    try:
        await client.wait_connected(2.0)
        await server.close()
        await wait_until(lambda: not client.connected)
        await asyncio.sleep(1.0)  # several failed attempts; back-off must be capped, not runaway
        assert 3 <= client.failed_attempts <= 12
        server = IgtlServer(port=port)
        await server.start()
        loop = asyncio.get_running_loop()
        restarted = loop.time()
        await client.wait_connected(2.0)
        assert loop.time() - restarted < 1.0  # at most one capped back-off period (0.2 s) plus slack
        assert client.connections == 2
        assert events == ["up", "down", "up"]
        await wait_until(lambda: bool(server.clients) and server.clients[0].header_version == 2)
    finally:
        await client.close()
        await server.close()
