"""Fixtures for the simulator tests: vicra-sim as a real subprocess, its control interface, and a
runner that executes ndicapy clients in a forked child under a wall-clock timeout (the binding holds
the GIL while it blocks, so an in-process timeout could not interrupt it)."""

from __future__ import annotations

import json
import multiprocessing
import os
import select
import socket
import subprocess
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROMS = ROOT / "configs" / "roms"
STYLUS_ROM = str(ROMS / "stylus.rom")
REFERENCE_ROM = str(ROMS / "reference.rom")
TOOL_ROM = str(ROMS / "tool.rom")
DRILL_ROM = str(ROMS / "drill.rom")
FEMUR_PATH = ROOT / "registration_service" / "data" / "ProximalFemur.ply"


@dataclass
class SimProcess:
    process: subprocess.Popen[bytes]
    endpoint: str  # pty path, or HOST:PORT with --tcp
    control_address: tuple[str, int]
    _control: socket.socket | None = field(default=None, repr=False)
    _buffer: bytes = b""

    def control(self, request: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
        return self.control_line((json.dumps(request) + "\n").encode(), timeout)

    def control_line(self, line: bytes, timeout: float = 5.0) -> dict[str, Any]:
        """Send one raw line on the control connection and return the decoded reply."""
        if self._control is None:
            self._control = socket.create_connection(self.control_address, timeout=timeout)
        self._control.settimeout(timeout)
        self._control.sendall(line)
        while b"\n" not in self._buffer:
            chunk = self._control.recv(65536)
            if not chunk:
                raise ConnectionError("control connection closed")
            self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        reply: dict[str, Any] = json.loads(line)
        return reply

    def ok(self, request: dict[str, Any]) -> dict[str, Any]:
        reply = self.control(request)
        assert reply["ok"] is True, reply
        return reply

    def stop(self) -> None:
        if self._control is not None:
            self._control.close()
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def _read_line(fd: int, timeout: float) -> str:
    """One stdout line, read byte by byte so that nothing beyond it is buffered away."""
    deadline = time.monotonic() + timeout
    line = b""
    while not line.endswith(b"\n"):
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            raise TimeoutError(f"vicra-sim printed no complete line (got {line!r})")
        byte = os.read(fd, 1)
        if not byte:
            raise EOFError(f"vicra-sim exited (got {line!r})")
        line += byte
    return line.decode().strip()


def start_sim(venv_bin: Path, *args: str) -> SimProcess:
    cmd = [str(venv_bin / "vicra-sim"), *args, "--control", "127.0.0.1:0"]
    if "--tcp" not in args:
        cmd.insert(1, "--pty")
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, bufsize=0)
    assert process.stdout is not None
    try:
        endpoint = _read_line(process.stdout.fileno(), 15)
        control_line = _read_line(process.stdout.fileno(), 5)
    except Exception:
        process.kill()
        raise
    host, port = control_line.split()[1].rsplit(":", 1)
    return SimProcess(process, endpoint, (host, int(port)))


@pytest.fixture
def sim_factory(venv_bin: Path) -> Iterator[Callable[..., SimProcess]]:
    started: list[SimProcess] = []

    def factory(*args: str) -> SimProcess:
        sim = start_sim(venv_bin, *args)
        started.append(sim)
        return sim

    yield factory
    for sim in started:
        sim.stop()


@pytest.fixture
def sim(sim_factory: Callable[..., SimProcess]) -> SimProcess:
    return sim_factory("--seed", "3", "--rate-hz", "50")


def _child(conn: Any, fn: Callable[..., Any], args: tuple[Any, ...]) -> None:
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        conn.close()
        os._exit(0)


def run_client(fn: Callable[..., Any], *args: Any, timeout: float = 30.0) -> Any:
    """Run ``fn(*args)`` in a forked child; return its result or fail with its traceback."""
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, fn, args))
    proc.start()
    child.close()
    if not parent.poll(timeout):
        proc.kill()
        proc.join(5)
        pytest.fail(f"client {fn.__name__} did not finish within {timeout} s")
    status, value = parent.recv()
    proc.join(5)
    if status == "error":
        pytest.fail(f"client {fn.__name__} failed:\n{value}")
    return value


class SerialClient:
    """A minimal Combined API host built on the project's codec and pyserial (timeouts everywhere)."""

    def __init__(self, path: str, timeout: float = 1.0) -> None:
        import serial

        from protocols.ndi import ReplyFramer

        self.port = serial.Serial(path, 9600, timeout=0.05)
        self.timeout = timeout
        self.framer = ReplyFramer()
        self.frames: list[bytes] = []

    def close(self) -> None:
        self.port.close()

    def read_frame(self, timeout: float | None = None) -> bytes | None:
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while not self.frames and time.monotonic() < deadline:
            self.frames += self.framer.feed(self.port.read(max(1, self.port.in_waiting)))
        return self.frames.pop(0) if self.frames else None

    def raw(self, command: bytes, timeout: float | None = None) -> bytes | None:
        self.port.write(command)
        return self.read_frame(timeout)

    def command(self, name: str, params: str = "") -> Any:
        from protocols.ndi import build_command, parse_reply, raise_for_reply

        frame = self.raw(build_command(name, params))
        if frame is None:
            raise TimeoutError(f"no reply to {name}")
        return raise_for_reply(parse_reply(frame))

    def load_tool(self, rom_path: str) -> int:
        from protocols.ndi import parse_phrq

        reply = self.command("PHRQ", "*********1****")
        handle = parse_phrq(reply.text)
        data = Path(rom_path).read_bytes()
        for address in range(0, len(data), 64):
            chunk = data[address : address + 64].ljust(64, b"\0")
            self.command("PVWR", f"{handle:02X}{address:04X}{chunk.hex().upper()}")
        self.command("PINIT", f"{handle:02X}")
        self.command("PENA", f"{handle:02X}D")
        return handle

    def bx(self, option: str = "0801") -> Any:
        from protocols.ndi import parse_bx

        frame = self.raw(f"BX:{option}".encode() + b"%04X\r" % _crc(f"BX:{option}".encode()))
        if frame is None:
            raise TimeoutError("no reply to BX")
        return parse_bx(frame)


def _crc(data: bytes) -> int:
    from protocols.ndi import crc16

    return crc16(data)


@pytest.fixture
def tracking_client(sim: SimProcess) -> Iterator[tuple[SimProcess, SerialClient, dict[str, int]]]:
    """The simulator tracking Stylus and Reference for a pyserial client at 9600 baud."""
    client = SerialClient(sim.endpoint)
    client.command("INIT")
    handles = {"Stylus": client.load_tool(STYLUS_ROM), "Reference": client.load_tool(REFERENCE_ROM)}
    client.command("TSTART")
    yield sim, client, handles
    client.close()
