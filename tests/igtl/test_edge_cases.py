"""Server and client edge cases: failing callbacks, bad handler results, hostile servers, churn."""

from __future__ import annotations

import asyncio
import os
import time

import numpy as np
import pytest
from support import wait_until

from protocols.igtl import (
    CommandRequest,
    CommandResult,
    IgtlConnectionError,
    Message,
    StringBody,
    TransformBody,
    build_command_message,
    encode_message,
    parse_command_reply,
    status_message,
    transform_message,
)
from protocols.igtl.client import IgtlClient
from protocols.igtl.server import ClientConnection, IgtlServer

pytestmark = pytest.mark.timeout(30)


async def test_bad_handler_results_become_fail_replies() -> None:
    async def handler(request: CommandRequest, conn: ClientConnection) -> CommandResult:
        if request.name == "Huge":
            return CommandResult(True, "ok", metadata={"Blob": "x" * 70000})
        return "not a result"  # type: ignore[return-value]

    async with IgtlServer(port=0, command_handler=handler) as server:  # noqa: SIM117
        async with IgtlClient("127.0.0.1", server.port) as client:
            await client.wait_connected(2.0)
            _, result = parse_command_reply(await client.request(build_command_message("Huge", {}, 1), 2.0))
            assert not result.ok and "64 KiB" in result.error
            _, result = parse_command_reply(await client.request(build_command_message("Odd", {}, 2), 2.0))
            assert not result.ok and "not CommandResult" in result.error


async def test_failing_callbacks_do_not_drop_the_client() -> None:
    seen: list[str] = []

    def on_connect(conn: ClientConnection) -> None:
        raise RuntimeError("connect callback broke")

    async def on_message(conn: ClientConnection, msg: Message) -> None:
        seen.append(msg.device_name)
        if msg.device_name == "bad":
            raise ValueError("message callback broke")

    async with IgtlServer(port=0, on_connect=on_connect, on_message=on_message) as server:  # noqa: SIM117
        async with IgtlClient("127.0.0.1", server.port) as client:
            await client.wait_connected(2.0)
            await client.send(Message("STRING", "bad", StringBody("x")))
            await client.send(Message("STRING", "good", StringBody("y")))
            await wait_until(lambda: seen == ["bad", "good"])
            assert len(server.clients) == 1 and client.connected


async def test_client_callback_errors_are_contained() -> None:
    got: list[str] = []

    def on_message(msg: Message) -> None:
        got.append(msg.device_name)
        raise RuntimeError("consumer broke")

    async with IgtlServer(port=0) as server:  # noqa: SIM117
        async with IgtlClient("127.0.0.1", server.port, on_message=on_message) as client:
            await client.wait_connected(2.0)
            await wait_until(lambda: bool(server.clients))
            server.broadcast(transform_message("A", np.eye(4)))
            server.broadcast(transform_message("B", np.eye(4)))
            await wait_until(lambda: got[-2:] == ["A", "B"])
            assert client.connected and client.connections == 1


async def _hostile_server(payload: bytes) -> tuple[asyncio.base_events.Server, list[int]]:
    accepted: list[int] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        accepted.append(1)
        writer.write(payload)
        await writer.drain()
        try:
            await reader.read()  # keep the connection open until the client gives up on it
        finally:
            writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0), accepted


async def test_client_reconnects_when_server_sends_garbage() -> None:
    server, accepted = await _hostile_server(b"\x00\x09" + os.urandom(200))
    port = server.sockets[0].getsockname()[1]
    downs: list[int] = []
    client = IgtlClient(
        "127.0.0.1", port, backoff_initial=0.05, backoff_max=0.1, on_disconnect=lambda: downs.append(1)
    )
    await client.start()
    try:
        await wait_until(lambda: len(accepted) >= 3 and len(downs) >= 2)
        assert client.connections >= 3
    finally:
        await client.close()
        server.close()


async def test_client_idle_timeout_reconnects_from_a_silent_server() -> None:
    server, accepted = await _hostile_server(b"")
    port = server.sockets[0].getsockname()[1]
    client = IgtlClient("127.0.0.1", port, idle_timeout=0.2, backoff_initial=0.05, backoff_max=0.1)
    await client.start()
    try:
        loop = asyncio.get_running_loop()
        start = loop.time()
        await wait_until(lambda: len(accepted) >= 2)
        assert loop.time() - start > 0.2
    finally:
        await client.close()
        server.close()


async def test_pending_request_fails_when_connection_drops() -> None:
    async def slow(request: CommandRequest, conn: ClientConnection) -> CommandResult:
        conn.close("test drops the client")
        return CommandResult(True)

    async with IgtlServer(port=0, command_handler=slow) as server:  # noqa: SIM117
        async with IgtlClient("127.0.0.1", server.port, backoff_initial=1.0, backoff_max=1.0) as client:
            await client.wait_connected(2.0)
            with pytest.raises(IgtlConnectionError):
                await client.request(build_command_message("X", {}, 1), 2.0)


async def test_connection_churn_leaves_nothing_behind() -> None:
    async with IgtlServer(port=0) as server:
        for i in range(60):
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            if i % 3 == 0:
                writer.write(
                    encode_message(status_message(header_version=2, metadata={"dummy": "dummy"}))[:40]
                )
            elif i % 3 == 1:
                writer.write(encode_message(Message("TRANSFORM", "T", TransformBody(np.eye(4)))))
            writer.close()
        await wait_until(lambda: server.clients == [])
        server.broadcast(transform_message("A", np.eye(4)))  # nobody there: no error


async def test_min_header_version_two_starts_clients_at_v2() -> None:
    async with IgtlServer(port=0, min_header_version=2) as server:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        await wait_until(lambda: bool(server.clients))
        assert server.clients[0].header_version == 2
        server.broadcast(transform_message("A", np.eye(4)))
        data = await asyncio.wait_for(reader.readexactly(58), 2.0)
        assert data[:2] == b"\x00\x02"
        writer.close()


async def test_server_close_disconnects_clients_and_rejects_bad_settings() -> None:
    server = IgtlServer(port=0)
    await server.start()
    with pytest.raises(RuntimeError):
        await server.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    await wait_until(lambda: bool(server.clients))
    await server.close()
    assert await asyncio.wait_for(reader.read(), 2.0) == b""
    writer.close()
    await server.close()  # idempotent
    for kwargs in (
        {"send_timeout": 0},
        {"keepalive_interval": -1},
        {"idle_timeout": 0},
        {"min_header_version": 3},
    ):
        with pytest.raises(ValueError):
            IgtlServer(port=0, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        IgtlClient("127.0.0.1", 1, backoff_initial=2.0, backoff_max=1.0)


async def test_slow_handler_backpressure_does_not_drop_a_busy_client() -> None:
    """More than the work-queue limit of messages waiting on a slow handler pauses reading, not the client."""
    release = asyncio.Event()
    handled: list[str] = []

    async def on_message(conn: ClientConnection, msg: Message) -> None:
        await release.wait()
        handled.append(msg.device_name)

    async with IgtlServer(port=0, on_message=on_message, header_timeout=0.2, idle_timeout=0.3) as server:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        one = encode_message(Message("STRING", "n", StringBody("z" * 1000)))
        writer.write(one * 2000)  # 2 MB; the trailing half message below keeps a partial message pending
        writer.write(one[:500])
        await asyncio.sleep(1.0)  # longer than header_timeout and idle_timeout
        assert len(server.clients) == 1, "a client whose reading we paused was dropped"
        release.set()
        writer.write(one[500:])
        await wait_until(lambda: len(handled) == 2001, timeout=10.0)
        writer.close()


async def test_server_that_drops_mid_message_gets_backed_off_reconnects_without_busy_loop() -> None:
    half = encode_message(transform_message("A", np.eye(4)))[:70]
    accepted: list[float] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        accepted.append(asyncio.get_running_loop().time())
        writer.write(half)
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    client = IgtlClient(
        "127.0.0.1", server.sockets[0].getsockname()[1], backoff_initial=0.05, backoff_max=0.4
    )
    await client.start()
    try:
        await wait_until(lambda: len(accepted) >= 2)
        cpu_before = time.process_time()
        await asyncio.sleep(1.5)
        cpu = time.process_time() - cpu_before
        gaps = [b - a for a, b in zip(accepted, accepted[1:], strict=False)]
        assert len(accepted) <= 10, f"reconnected {len(accepted)} times: back-off not applied"
        assert max(gaps[-2:]) >= 0.3  # grew to the 0.4 s cap
        assert cpu < 0.1
    finally:
        await client.close()
        server.close()
