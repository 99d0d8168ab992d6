"""Fixtures and shared functions for the OpenIGTLink tests."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable

import pytest

from protocols.igtl import Message, MessageDecoder, encode_message
from protocols.igtl.server import IgtlServer


class RawPeer:
    """A bare TCP peer that speaks bytes and decodes what it receives with our decoder."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self.decoder = MessageDecoder()
        self.received: list[Message] = []

    @classmethod
    async def connect(cls, port: int, host: str = "127.0.0.1") -> RawPeer:
        reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), 2.0)
        return cls(reader, writer)

    async def send(self, msg: Message) -> None:
        await self.send_bytes(encode_message(msg))

    async def send_bytes(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def receive_until(self, predicate: Callable[[Message], bool], timeout: float = 2.0) -> Message:
        """Read until a message matching ``predicate`` arrives; every message is kept in ``received``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        for msg in self.received:
            if predicate(msg):
                self.received.remove(msg)
                return msg
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise TimeoutError("expected message did not arrive")
            data = await asyncio.wait_for(self.reader.read(65536), remaining)
            if not data:
                raise ConnectionError("closed by the server")
            self.received.extend(self.decoder.feed(data))
            for msg in self.received:
                if predicate(msg):
                    self.received.remove(msg)
                    return msg

    async def is_closed_by_server(self, timeout: float) -> bool:
        """True if the server closes the connection within ``timeout`` (data is drained meanwhile)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        try:
            while True:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    return False
                data = await asyncio.wait_for(self.reader.read(65536), remaining)
                if not data:
                    return True
        except (asyncio.TimeoutError, TimeoutError):
            return False
        except ConnectionError:
            return True

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError, asyncio.TimeoutError, TimeoutError):
            await asyncio.wait_for(self.writer.wait_closed(), 1.0)


@pytest.fixture
async def server_factory() -> AsyncIterator[Callable[..., asyncio.Future[IgtlServer]]]:
    servers: list[IgtlServer] = []

    async def make(**kwargs: object) -> IgtlServer:
        server = IgtlServer("127.0.0.1", 0, **kwargs)  # type: ignore[arg-type]
        await server.start()
        servers.append(server)
        return server

    yield make  # type: ignore[misc]
    for server in servers:
        await server.close()


@pytest.fixture
async def connect_peer() -> AsyncIterator[Callable[[int], asyncio.Future[RawPeer]]]:
    """``await connect_peer(port)`` gives a :class:`RawPeer`; all are closed after the test."""
    peers: list[RawPeer] = []

    async def connect(port: int) -> RawPeer:
        peer = await RawPeer.connect(port)
        peers.append(peer)
        return peer

    yield connect  # type: ignore[misc]
    for peer in peers:
        await peer.close()
