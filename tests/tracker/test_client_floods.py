"""Client traffic never delays the device poll: a client writing thousands of commands in one write, on a
pty and over TCP, leaves a well-behaved C++ receiver its rate and GetStatus its answer.

Real processes: vicra-sim, tracker-server and the reference C++ receiver (igtl_recv_count); the flooding
clients are raw sockets. Rates are compared with the same receiver's rate just before, in the same run.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.faults.harness import RateMeter, measure_rate
from navdemo.compose import free_local_port
from protocols.igtl.codec import encode_message
from protocols.igtl.commands import build_command_message

from .helpers import SimProcess, TrackerServerProcess, stop_process
from .test_end_to_end import StreamWatcher

pytestmark = pytest.mark.timeout(90)

WINDOW_S = 3.0


@pytest.fixture(scope="module", params=["pty", "tcp"])
def stack(request: pytest.FixtureRequest) -> Iterator[tuple[SimProcess, TrackerServerProcess]]:
    sim = SimProcess(rate_hz=20, tcp_port=free_local_port() if request.param == "tcp" else None)
    server = TrackerServerProcess(sim.url)
    yield sim, server
    log = server.close()
    sim.close()
    assert "Traceback" not in log, log
    assert "no reply within" not in log, "the device poll timed out"


def _flood(port: int, payload: bytes, read: bool, stop: threading.Event) -> None:
    """Write ``payload`` in one go, then (if ``read``) keep reading replies until ``stop``."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(payload)
        while read and not stop.is_set():
            try:
                if not s.recv(1 << 20):
                    break
            except OSError:
                break
        stop.wait(WINDOW_S)


def _flood_window(
    port: int, watcher: StreamWatcher, payload: bytes, reads_replies: bool
) -> tuple[float, list[float]]:
    """The receiver's rate while two clients flood, and the GetStatus round trips meanwhile."""
    stop = threading.Event()
    flooders = [
        threading.Thread(target=_flood, args=(port, payload, reads_replies, stop), daemon=True)
        for _ in range(2)
    ]
    receiver = RateMeter(port, WINDOW_S)
    answered = []
    try:
        time.sleep(0.2)
        for flooder in flooders:
            flooder.start()
        for _ in range(10):
            started = time.monotonic()
            status = watcher.command("GetStatus")
            answered.append(time.monotonic() - started)
            assert status["ok"] == "True" and status["state"] == "tracking"
            time.sleep(0.1)
        rate, _ = receiver.result()
    finally:
        stop.set()
        stop_process(receiver.proc)
    return rate, answered


@pytest.mark.parametrize("reads_replies", [False, True], ids=["never-reads", "reads"])
def test_command_flood_in_one_write_leaves_the_stream_and_getstatus(
    igtl_peers: Path, stack: tuple[SimProcess, TrackerServerProcess], reads_replies: bool
) -> None:
    _, server = stack
    commands = [build_command_message("GetStatus", None, i) for i in range(1, 4001)]
    commands += [build_command_message("Bogus", {"X": "y" * 200}, i) for i in range(4001, 6001)]
    payload = b"".join(encode_message(m) for m in commands)
    watcher = StreamWatcher(server.port)
    try:
        watcher.wait_valid(time.monotonic(), 10)
        # On a shared machine one window can lose frames to other load: the target must hold in one of
        # three (baseline, flood) pairs; a server that the flood really slows fails all three.
        tries = []
        for _ in range(3):
            baseline = measure_rate(server.port, WINDOW_S)
            during, answered = _flood_window(server.port, watcher, payload, reads_replies)
            tries.append((during, baseline, max(answered)))
            if during >= 0.95 * baseline:
                break
        during, baseline, slowest = tries[-1]
        assert during >= 0.95 * baseline, tries
        # "Quickly" with a wide margin for a shared machine; the fault suite measures the p99.
        assert slowest < 1.0, tries
        assert watcher.connections == 1
        assert server.proc.poll() is None
    finally:
        watcher.close()
