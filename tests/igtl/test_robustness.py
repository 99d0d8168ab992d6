"""Server robustness: hostile or broken peers never stop the stream to others nor leave the server busy."""

from __future__ import annotations

import asyncio
import os
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from protocols.igtl import (
    Message,
    MessageDecoder,
    QueryBody,
    StatusBody,
    StringBody,
    TransformBody,
    encode_message,
    transform_message,
)
from protocols.igtl.server import IgtlServer

pytestmark = pytest.mark.timeout(30)


def _pose(i: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = [float(i), 0.0, 0.0]
    return m


async def _stream(server: IgtlServer, stop: asyncio.Event, rate_hz: float = 200.0) -> int:
    count = 0
    while not stop.is_set():
        server.broadcast(transform_message("StylusToTracker", _pose(count), time.time()))
        count += 1
        await asyncio.sleep(1.0 / rate_hz)
    return count


async def _open(port: int, rcvbuf: int | None = None) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    if rcvbuf is None:
        return await asyncio.open_connection("127.0.0.1", port)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    return await asyncio.open_connection(sock=sock)


async def _closed_by_server(reader: asyncio.StreamReader, timeout: float) -> float | None:
    """Seconds until the server closed the connection (reading and discarding data), or None."""
    loop = asyncio.get_running_loop()
    start = loop.time()
    try:
        while True:
            remaining = start + timeout - loop.time()
            if remaining <= 0:
                return None
            if not await asyncio.wait_for(reader.read(65536), remaining):
                return loop.time() - start
    except (asyncio.TimeoutError, TimeoutError):
        return None
    except ConnectionError:
        return loop.time() - start


def _header(type_name: bytes, body_size: int, version: int = 1, crc: int = 0) -> bytes:
    return struct.pack(">H12s20sQQQ", version, type_name, b"evil", 0, body_size, crc)


async def test_hostile_peers_do_not_disturb_the_stream_and_leave_server_idle(igtl_peers: Path) -> None:
    server = IgtlServer(port=0, header_timeout=0.3, keepalive_interval=0.25)
    await server.start()
    stop = asyncio.Event()
    try:
        receiver = await asyncio.create_subprocess_exec(
            str(igtl_peers / "igtl_recv_count"), "127.0.0.1", str(server.port), "0", "--duration-s", "2.5",
            "--quiet", "--expect-type", "TRANSFORM", "--expect-device", "StylusToTracker", "--timeout-ms", "500",
            stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        while not server.clients:
            await asyncio.sleep(0.01)
        streamer = asyncio.create_task(_stream(server, stop))
        await asyncio.sleep(0.2)

        # Random bytes: not a header -> dropped at once.
        r1, w1 = await _open(server.port)
        w1.write(b"\x00\x01" + os.urandom(4094))
        # A 2 GiB declared body -> dropped at once, nothing allocated.
        r2, w2 = await _open(server.port)
        w2.write(_header(b"IMAGE", 2 * 1024**3))
        # Slow-loris: part of a header, then silence; part of a body, then silence.
        r3, w3 = await _open(server.port)
        w3.write(_header(b"STRING", 100)[:30])
        r4, w4 = await _open(server.port)
        w4.write(_header(b"STRING", 1000) + b"x" * 10)
        # Bad CRC messages: dropped, connection kept, then a valid GET_STATUS is answered.
        r5, w5 = await _open(server.port)
        bad = bytearray(encode_message(Message("STRING", "s", StringBody("hello"))))
        bad[57] ^= 1
        w5.write(bytes(bad) * 20 + encode_message(Message("GET_STATUS", "", QueryBody())))
        # Disconnect in the middle of a message.
        _, w6 = await _open(server.port)
        w6.write(_header(b"TRANSFORM", 48) + b"\x00" * 20)
        await w6.drain()
        w6.close()

        closed = await asyncio.gather(
            _closed_by_server(r1, 1.0),
            _closed_by_server(r2, 1.0),
            _closed_by_server(r3, 2.0),
            _closed_by_server(r4, 2.0),
        )
        assert closed[0] is not None and closed[0] < 1.0  # at once (slack for a loaded machine)
        assert closed[1] is not None and closed[1] < 1.0
        assert closed[2] is not None and 0.25 <= closed[2] < 2.0  # header_timeout 0.3 s
        assert closed[3] is not None and 0.25 <= closed[3] < 2.0
        status = await asyncio.wait_for(r5.read(65536), 1.0)
        assert b"STATUS" in status
        assert len(server.clients) == 2  # the C++ receiver and the bad-CRC peer

        out, _ = await asyncio.wait_for(receiver.communicate(), 10)
        stop.set()
        sent = await streamer
        text = out.decode()
        assert receiver.returncode == 0, text
        received = int(text.split("received=")[1].split()[0])
        assert received >= 0.8 * sent, (received, sent, text)  # the receiver started before the stream
        assert "crc_fail=0" in text

        w5.close()
        for w in (w1, w2, w3, w4):
            w.close()
        await asyncio.sleep(0.3)
        assert server.clients == []
        cpu_before = time.process_time()
        await asyncio.sleep(1.0)
        cpu_used = time.process_time() - cpu_before
        assert cpu_used < 0.1, f"server busy while idle: {cpu_used:.3f} s CPU in 1 s"
    finally:
        stop.set()
        await server.close()


async def test_dead_reader_dropped_after_send_timeout_others_unaffected() -> None:
    server = IgtlServer(port=0, send_timeout=0.3)
    await server.start()
    stop = asyncio.Event()
    try:
        good_reader, good_writer = await _open(server.port)
        _, dead_writer = await _open(server.port, rcvbuf=4096)
        while len(server.clients) < 2:
            await asyncio.sleep(0.01)
        good_peer = "127.0.0.1:{}".format(good_writer.get_extra_info("sockname")[1])
        good = next(c for c in server.clients if c.peer == good_peer)
        dead = next(c for c in server.clients if c is not good)
        streamer = asyncio.create_task(_stream(server, stop, rate_hz=100))
        big = Message("STRING", "Report", StringBody("x" * 60000))
        for _ in range(150):  # about 9 MB that the dead reader never reads (more than kernel buffers hold)
            dead.send(big)
        loop = asyncio.get_running_loop()
        start = loop.time()
        gaps: list[float] = []
        last = loop.time()
        while dead in server.clients and loop.time() - start < 5.0:
            data = await asyncio.wait_for(good_reader.read(65536), 1.0)
            assert data
            now = loop.time()
            gaps.append(now - last)
            last = now
        dropped_after = loop.time() - start
        assert dead not in server.clients, "dead reader was never dropped"
        assert dropped_after < 3.0  # send_timeout 0.3 s, with room for a loaded CI machine
        assert max(gaps) < 1.0  # 100 Hz stream kept flowing while the dead reader was pending
        assert good in server.clients
        stop.set()
        await streamer
        dead_writer.close()
        good_writer.close()
    finally:
        stop.set()
        await server.close()


async def test_congested_client_gets_reliable_data_then_newest_stream_per_device() -> None:
    server = IgtlServer(port=0, send_timeout=5.0, keepalive_interval=10.0)
    await server.start()
    try:
        reader, writer = await _open(server.port, rcvbuf=4096)
        while not server.clients:
            await asyncio.sleep(0.01)
        conn = server.clients[0]
        for i in range(120):  # 7.2 MB: more than the kernel buffers hold, so the socket congests
            conn.send(Message("STRING", f"R{i}", StringBody("y" * 60000)))
        await asyncio.sleep(0.05)  # written out (one send per loop iteration): the socket is now congested
        for i in range(200):
            server.broadcast(Message("TRANSFORM", "A", TransformBody(_pose(i))))
            server.broadcast(Message("TRANSFORM", "B", TransformBody(_pose(1000 + i))))
        assert conn.stream_dropped > 300
        decoder = MessageDecoder()
        received: list[Message] = []
        while len(received) < 120 or not any(m.device_name == "B" for m in received):
            data = await asyncio.wait_for(reader.read(1 << 16), 2.0)
            assert data
            received.extend(decoder.feed(data))
        strings = [m.device_name for m in received if m.type == "STRING"]
        assert strings == [f"R{i}" for i in range(120)]  # reliable: all of them, in order
        transforms = [m for m in received if m.type == "TRANSFORM"]
        assert transforms[-1].device_name == "B"
        final = {m.device_name: m.body.matrix[0, 3] for m in transforms if isinstance(m.body, TransformBody)}
        assert final == {"A": 199.0, "B": 1199.0}  # the newest of each survived
        assert len(transforms) < 100  # the stale ones were dropped, not queued
        writer.close()
    finally:
        await server.close()


async def test_idle_timeout_drops_silent_peer_but_not_one_sending_keepalives() -> None:
    server = IgtlServer(port=0, idle_timeout=1.0)
    await server.start()
    try:
        silent_reader, silent_writer = await _open(server.port)
        _, talker_writer = await _open(server.port)
        keepalive = encode_message(Message("STATUS", "", StatusBody(1)))

        async def talk() -> None:
            for _ in range(25):
                talker_writer.write(keepalive)
                await asyncio.sleep(0.1)

        talking = asyncio.create_task(talk())
        closed_after = await _closed_by_server(silent_reader, 4.0)
        assert closed_after is not None and 0.95 <= closed_after < 4.0  # idle_timeout 1 s
        await talking
        assert len(server.clients) == 1
        silent_writer.close()
        talker_writer.close()
    finally:
        await server.close()


async def test_client_disconnecting_mid_message_is_cleaned_up_without_busy_loop() -> None:
    server = IgtlServer(port=0, header_timeout=30.0)
    await server.start()
    try:
        for _ in range(5):
            _, writer = await _open(server.port)
            writer.write(_header(b"POLYDATA", 100000) + b"\x01" * 5000)
            await writer.drain()
            writer.close()
        await asyncio.sleep(0.3)
        assert server.clients == []
        cpu_before = time.process_time()
        await asyncio.sleep(1.0)
        assert time.process_time() - cpu_before < 0.1  # a busy loop would use about 1 s
    finally:
        await server.close()
