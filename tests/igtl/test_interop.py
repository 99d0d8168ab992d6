"""Interoperability with the reference C++ library (libOpenIGTLink peers in .peers/) and with pyigtl."""

from __future__ import annotations

import asyncio
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from navdemo.compose import free_local_port
from protocols.igtl import (
    Message,
    MessageDecoder,
    PointBody,
    PointElement,
    PolyDataAttribute,
    PolyDataBody,
    RawBody,
    StatusBody,
    StringBody,
    TransformBody,
    transform_message,
)
from protocols.igtl.client import IgtlClient
from protocols.igtl.server import IgtlServer

pytestmark = pytest.mark.timeout(30)


ALL_TYPES = ["TRANSFORM", "POSITION", "POINT", "STRING", "STATUS", "POLYDATA"]


def _rotation_z(angle: float, t: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    m[:3, 3] = t
    return m


async def _wait_clients(server: IgtlServer, n: int, timeout: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while len(server.clients) < n:
        if loop.time() > deadline:
            raise TimeoutError(f"{n} client(s) did not connect")
        await asyncio.sleep(0.01)


async def test_cpp_receiver_accepts_every_body_type(igtl_peers: Path) -> None:
    """igtl_recv_count checks header, CRC (twice) and lets the library unpack each body."""
    async with IgtlServer(port=0, keepalive_interval=10.0) as server:
        proc = await asyncio.create_subprocess_exec(
            str(igtl_peers / "igtl_recv_count"), "127.0.0.1", str(server.port), "7",
            stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        await _wait_clients(server, 1)
        conn = server.clients[0]
        server.broadcast(
            transform_message("StylusToTracker", _rotation_z(0.3, (1.0, -2.5, 300.0)), 1700000000.25)
        )
        conn.send(Message("STRING", "Hello", StringBody("Grüße aus Bern", 106)))
        conn.send(
            Message("POINT", "F", PointBody((PointElement("F-1", (1, 2, 3), "Unselected", diameter=2.0),)))
        )
        attribute = PolyDataAttribute(0x00, "attr", np.arange(3.0))
        conn.send(
            Message(
                "POLYDATA", "Model", PolyDataBody(np.eye(3), polygons=((0, 1, 2),), attributes=(attribute,))
            )
        )
        conn.send(Message("STATUS", "Tracker", StatusBody(13, -5, "NotReady", "starting up")))
        conn.send(Message("TRANSFORM", "A" * 30, TransformBody(np.eye(4))))  # cut to 20 bytes on the wire
        conn.header_version = 2
        server.broadcast(
            transform_message("StylusTipToReference", np.eye(4), 1700000000.25, status="MISSING")
        )
        out, _ = await asyncio.wait_for(proc.communicate(), 10)
    text = out.decode()
    assert proc.returncode == 0, text
    lines = text.splitlines()
    assert "SUMMARY received=7 crc_fail=0" in lines[-1]
    assert (
        'type=TRANSFORM device="StylusToTracker" ts=1700000000.250000000 hv=1 body=48 crc=ok lib=ok'
        in lines[0]
    )
    c, s = math.cos(0.3), math.sin(0.3)
    numbers = [float(v) for v in re.search(r"m34=(\S+)", lines[0]).group(1).split(",")]  # type: ignore[union-attr]
    np.testing.assert_allclose(numbers, [c, -s, 0, 1.0, s, c, 0, -2.5, 0, 0, 1, 300.0], atol=1e-6)
    assert 'lib=ok encoding=106 string="Grüße aus Bern"' in lines[1]
    assert "lib=ok points=1 [F-1 grp=Unselected pos=1,2,3 r=2]" in lines[2]
    assert (
        "lib=ok npoints=3 p0=1,0,0 nvertices=0 nlines=0 npolygons=1 polygons0=[0,1,2] nstrips=0 nattributes=1"
        in lines[3]
    )
    assert 'lib=ok code=13 subcode=-5 error_name="NotReady" status="starting up"' in lines[4]
    assert 'device="AAAAAAAAAAAAAAAAAAAA"' in lines[5] and "crc=ok lib=ok" in lines[5]
    assert (
        'type=TRANSFORM device="StylusTipToReference"' in lines[6]
        and "hv=2" in lines[6]
        and "crc=ok" in lines[6]
    )


async def test_cpp_receiver_strict_stream_of_transforms(igtl_peers: Path) -> None:
    """A 1000-message stream, type and device checked by the library receiver, with keep-alives disabled."""
    async with IgtlServer(port=0, keepalive_interval=10.0) as server:
        proc = await asyncio.create_subprocess_exec(
            str(igtl_peers / "igtl_recv_count"), "127.0.0.1", str(server.port), "1000", "--quiet",
            "--expect-type", "TRANSFORM", "--expect-device", "StylusToTracker",
            stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        await _wait_clients(server, 1)
        for i in range(1000):
            server.broadcast(
                transform_message("StylusToTracker", _rotation_z(0.001 * i, (i, 0, 0)), 1.7e9 + i)
            )
            if i % 100 == 99:
                await asyncio.sleep(0)
        out, _ = await asyncio.wait_for(proc.communicate(), 10)
    assert proc.returncode == 0, out.decode()
    assert "SUMMARY received=1000 crc_fail=0" in out.decode()


def _parse_sent(stdout: str) -> list[dict[str, str]]:
    sent = []
    for line in stdout.splitlines():
        match = re.match(r"#\d+ type=(\S+) device=\"([^\"]*)\" ts=(\d+)\.(\d+) size=(\d+) (.*)", line)
        if match:
            sent.append(
                {
                    "type": match[1],
                    "device": match[2],
                    "sec": match[3],
                    "ns": match[4],
                    "size": match[5],
                    "desc": match[6],
                }
            )
    return sent


async def _receive_from_cpp_sender(
    igtl_peers: Path, *extra: str, count: int
) -> tuple[list[Message], str, IgtlClient]:
    port = free_local_port()
    proc = await asyncio.create_subprocess_exec(
        str(igtl_peers / "igtl_send"), "127.0.0.1", str(port), "--listen", "--types", ",".join(ALL_TYPES),
        "--count", str(count), "--fps", "0", "--device", "Probe", "--linger-ms", "500", *extra,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    received: list[Message] = []
    client = IgtlClient("127.0.0.1", port, on_message=received.append, backoff_initial=0.02, backoff_max=0.1)
    await client.start()
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), 10)
        await asyncio.sleep(0.05)
    finally:
        await client.close()
    assert proc.returncode == 0, out.decode()
    return received, out.decode(), client


async def test_client_decodes_every_type_the_cpp_library_sends(igtl_peers: Path) -> None:
    received, stdout, client = await _receive_from_cpp_sender(igtl_peers, count=12)
    sent = _parse_sent(stdout)
    assert len(sent) == 12 and len(received) == 12
    assert client.crc_errors == 0
    for i, (msg, info) in enumerate(zip(received, sent, strict=True)):
        assert msg.type == info["type"] and msg.device_name == "Probe" and msg.header_version == 1
        assert abs(msg.timestamp - (int(info["sec"]) + int(info["ns"]) * 1e-9)) < 1e-6
        if msg.type == "TRANSFORM":
            assert isinstance(msg.body, TransformBody)
            a = np.float32(0.1) * np.float32(i)
            expected = _rotation_z(float(a), (10.0 + i, 20.0 + 0.5 * i, -30.0 + 0.25 * i))
            np.testing.assert_allclose(msg.body.matrix, expected, atol=1e-5)
        elif msg.type == "POSITION":
            assert isinstance(msg.body, RawBody) and len(msg.body.data) == 28
        elif msg.type == "POINT":
            assert isinstance(msg.body, PointBody) and len(msg.body.points) == 2
            first, second = msg.body.points
            assert first.name == f"P0_{i}" and first.group == "Fiducials" and first.rgba == (255, 0, 0, 255)
            assert first.position == (float(i), 2.0 * i, 3.0 * i) and first.diameter == 5.0
            assert second.position == (1.5, 2.5, 3.5) and second.rgba == (255, 255, 0, 255)
        elif msg.type == "STRING":
            assert msg.body == StringBody(f"Hello from libOpenIGTLink #{i}", 3)
        elif msg.type == "STATUS":
            assert msg.body == StatusBody(1, i, "OK", f"status #{i}")
        elif msg.type == "POLYDATA":
            body = msg.body
            assert isinstance(body, PolyDataBody)
            assert body.points.shape == (8, 3) and body.points[6].tolist() == [1.0, 1.0, 1.0]
            assert body.polygons[0] == (0, 3, 2, 1) and len(body.polygons) == 6
            assert body.vertices == body.lines == body.strips == ()
            assert len(body.attributes) == 1
            attribute = body.attributes[0]
            assert attribute.type == 0x00 and attribute.name == "attr"
            assert attribute.data.ravel().tolist() == [0, 1, 2, 3, 4, 5, 6, 7]


async def test_corrupted_crc_from_cpp_sender_is_dropped_and_counted(igtl_peers: Path) -> None:
    received, stdout, client = await _receive_from_cpp_sender(igtl_peers, "--corrupt-crc", count=12)
    assert "crc=CORRUPTED" in stdout
    assert received == [] and client.crc_errors == 12


async def test_cpp_sender_stream_into_decoder_chunked(igtl_peers: Path) -> None:
    """The library's byte stream fed to our decoder in odd-sized chunks gives the same messages."""
    port = free_local_port()
    proc = await asyncio.create_subprocess_exec(
        str(igtl_peers / "igtl_send"), "127.0.0.1", str(port), "--listen", "--types", ",".join(ALL_TYPES),
        "--count", "30", "--fps", "0", "--quiet", "--linger-ms", "100",
        stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    data = b""
    for _ in range(100):
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            break
        except OSError:
            await asyncio.sleep(0.02)
    else:
        pytest.fail("igtl_send did not listen")
    while chunk := await asyncio.wait_for(reader.read(65536), 5):
        data += chunk
    writer.close()
    await proc.wait()
    whole = MessageDecoder().feed(data)
    decoder = MessageDecoder()
    pieces: list[Message] = []
    for start in range(0, len(data), 7):
        pieces.extend(decoder.feed(data[start : start + 7]))
    assert len(whole) == 30 and [m.type for m in whole] == ALL_TYPES * 5
    assert pieces == whole and decoder.pending_bytes == 0


def test_pyigtl_client_receives_our_transform_stream(tmp_path: Path) -> None:
    """pyigtl.OpenIGTLinkClient (test dependency only) reads the TRANSFORM stream of our server."""
    script = tmp_path / "serve.py"
    script.write_text(
        "import asyncio, sys, numpy as np\n"
        "from protocols.igtl import transform_message\n"
        "from protocols.igtl.server import IgtlServer\n"
        "async def main():\n"
        "    server = IgtlServer(port=int(sys.argv[1]))\n"
        "    await server.start()\n"
        "    print('ready', flush=True)\n"
        "    for i in range(400):\n"
        "        m = np.eye(4); m[:3, 3] = [i, 2.0 * i, -3.0]\n"
        "        server.broadcast(transform_message('StylusToTracker', m, 1.7e9 + i))\n"
        "        await asyncio.sleep(0.01)\n"
        "    await server.close()\n"
        "asyncio.run(main())\n"
    )
    import subprocess

    import pyigtl

    port = free_local_port()
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen(
        [sys.executable, str(script), str(port)], stdout=subprocess.PIPE, text=True, cwd=root
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", port, start_now=True)
        try:
            message = client.wait_for_message("StylusToTracker", timeout=5)
            assert message is not None, "pyigtl received no TRANSFORM"
            matrix = np.asarray(message.matrix)
            i = matrix[0, 3]
            np.testing.assert_allclose(matrix[:3, 3], [i, 2.0 * i, -3.0])
            np.testing.assert_allclose(matrix[:3, :3], np.eye(3))
            later = client.wait_for_message("StylusToTracker", timeout=5)
            assert later is not None and np.asarray(later.matrix)[0, 3] > i
        finally:
            client.stop()
    finally:
        proc.kill()
        proc.wait(5)


async def test_our_client_sends_to_cpp_receiver(igtl_peers: Path) -> None:
    """igtl_recv_count --listen checks what our client sends (the v2 hello first, then pushed data)."""
    port = free_local_port()
    proc = await asyncio.create_subprocess_exec(
        str(igtl_peers / "igtl_recv_count"), "127.0.0.1", str(port), "5", "--listen",
        stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    client = IgtlClient("127.0.0.1", port, backoff_initial=0.02, backoff_max=0.1)
    await client.start()
    try:
        await client.wait_connected(5.0)
        element = PointElement("Landmark-1", (10.0, -20.0, 30.5), "Planned", (0, 255, 0, 255))
        await client.send(Message("POINT", "PlannedLandmarks", PointBody((element,))))
        mesh = PolyDataBody(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0.0]]), polygons=((0, 1, 2),))
        await client.send(Message("POLYDATA", "Model", mesh))
        await client.send(Message("STRING", "CMD_3", StringBody('<Command Name="GetStatus" />')))
        pose = np.eye(4)
        pose[:3, 3] = [1.0, 2.0, 3.0]
        await client.send(transform_message("PointerToRas", pose, 5.0, header_version=1))
        out, _ = await asyncio.wait_for(proc.communicate(), 10)
    finally:
        await client.close()
    text = out.decode()
    lines = text.splitlines()
    assert proc.returncode == 0, text
    assert "SUMMARY received=5 crc_fail=0" in lines[-1]
    assert 'type=STATUS device=""' in lines[0] and "hv=2" in lines[0] and "crc=ok" in lines[0]
    assert "lib=ok points=1 [Landmark-1 grp=Planned pos=10,-20,30.5 r=0]" in lines[1]
    assert "lib=ok npoints=3 p0=0,0,0 nvertices=0 nlines=0 npolygons=1 polygons0=[0,1,2]" in lines[2]
    assert 'device="CMD_3"' in lines[3] and 'string="<Command Name="GetStatus" />"' in lines[3]
    assert "lib=ok m34=1,0,0,1,0,1,0,2,0,0,1,3" in lines[4]
