"""Hot-path figures of the server: fan-out throughput and added latency, measured with the C++ receiver.

The targets are >= 20,000 TRANSFORM/s per CPU-second and <= 0.5 ms median added latency. The machine is
shared, so the assertions use safety margins; the measured numbers are printed (pytest -s) for the record.
"""

from __future__ import annotations

import asyncio
import re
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
async def test_fan_out_throughput(igtl_peers: Path, clients: int) -> None:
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
    per_cpu_second = count / cpu
    print(
        f"\n{clients} client(s): {per_cpu_second:.0f} TRANSFORM/s per CPU-second, {count / wall:.0f}/s wall"
    )
    assert per_cpu_second > (10000 if clients == 1 else 5000)


async def test_added_latency_median(igtl_peers: Path) -> None:
    async with IgtlServer(port=0, keepalive_interval=10.0) as server:
        (proc,) = await _receivers(igtl_peers, server, 1, "300", "--quiet", "--latency")
        await asyncio.sleep(0.05)
        for _ in range(300):
            server.broadcast(transform_message("StylusToTracker", np.eye(4), time.time()))
            await asyncio.sleep(0.003)
        out = (await asyncio.wait_for(proc.communicate(), 10))[0].decode()
    assert proc.returncode == 0, out
    median_us = float(re.search(r"lat_us_median=([\d.]+)", out).group(1))  # type: ignore[union-attr]
    print(f"\nlatency from stamping to C++ receipt: {out.strip()}")
    assert median_us < 2000.0  # target 500 us; margin for a loaded shared machine
