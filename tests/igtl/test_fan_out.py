"""Fan-out at full speed to several C++ receivers with a mix of header versions: nothing lost or corrupted.

Speed (TRANSFORM/s per CPU-second, added latency) is measured by ``make bench`` (bench/tracking.py), not here.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from protocols.igtl import transform_message
from protocols.igtl.server import IgtlServer

pytestmark = pytest.mark.timeout(60)


async def _receivers(peers: Path, server: IgtlServer, n: int, *args: str) -> list[asyncio.subprocess.Process]:
    procs = [
        await asyncio.create_subprocess_exec(
            str(peers / "igtl_recv_count"),
            "127.0.0.1",
            str(server.port),
            *args,
            stdout=asyncio.subprocess.PIPE,
        )
        for _ in range(n)
    ]
    loop = asyncio.get_running_loop()
    deadline = loop.time() + 5.0
    while len(server.clients) < n:
        assert loop.time() < deadline, "receivers did not connect"
        await asyncio.sleep(0.01)
    return procs


@pytest.mark.parametrize("clients", [1, 4])
async def test_fan_out_delivers_every_message_intact(igtl_peers: Path, clients: int) -> None:
    count = 20000
    async with IgtlServer(port=0, keepalive_interval=10.0) as server:
        procs = await _receivers(igtl_peers, server, clients, str(count), "--quiet")
        for client in server.clients[: clients // 2]:
            client.header_version = 2  # a mix of v1 and v2 clients: two encodings per message
        matrix = np.eye(4)
        cpu_start, wall_start = time.process_time(), time.perf_counter()
        for i in range(count):
            matrix[0, 3] = i
            server.broadcast(transform_message("StylusToTracker", matrix, 1.7e9 + i * 1e-3))
            if i % 50 == 49:
                await asyncio.sleep(0)
        outputs = [(await asyncio.wait_for(p.communicate(), 20))[0].decode() for p in procs]
        cpu = time.process_time() - cpu_start
        wall = time.perf_counter() - wall_start
    for proc, out in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, out
        assert f"SUMMARY received={count} crc_fail=0" in out
    print(f"\n{clients} client(s): {count / cpu:.0f} TRANSFORM/s per CPU-second, {count / wall:.0f}/s wall")
