"""RegistrationService over real sockets: OpenIGTLink inputs, both command forms, outputs on connect.

The tracker side is an in-process OpenIGTLink server publishing PLUS-style TRANSFORMs (the protocol
library's own server); the multi-process run with vicra-sim and tracker-server is in test_processes.py.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from support import wait_until

from protocols.igtl.client import IgtlClient
from protocols.igtl.codec import (
    Message,
    PointBody,
    PointElement,
    PolyDataBody,
    transform_message,
)
from protocols.igtl.commands import build_command_message, parse_command_reply
from protocols.igtl.server import IgtlServer
from registration_service.config import BUNDLED_FEMUR, Endpoint, ServiceConfig
from registration_service.io.mesh import load_mesh
from registration_service.service import RegistrationService

from .conftest import TIP, TRUE_REFERENCE_TO_RAS, Stylus, spread_points

pytestmark = pytest.mark.timeout(60)


class Harness:
    def __init__(self, service: RegistrationService, tracker: IgtlServer) -> None:
        self.service = service
        self.tracker = tracker
        self.received: list[Message] = []
        self.client = IgtlClient("127.0.0.1", service.server.port, on_message=self.received.append)
        self.tip = np.zeros(3)
        self.visible = True
        self._next_id = 1
        self.igtl_peers = Path()

    async def command(
        self, name: str, legacy: bool = False, **attributes: object
    ) -> tuple[bool, str, dict[str, str]]:
        self._next_id += 1
        msg = build_command_message(
            name, {k: str(v) for k, v in attributes.items()}, self._next_id, legacy=legacy
        )
        reply = await self.client.request(msg, timeout=20)
        command_id, result = parse_command_reply(reply)
        assert command_id == self._next_id
        if legacy:
            assert reply.device_name == f"ACK_{self._next_id}"
        else:
            assert reply.type == "RTS_COMMAND"
        return result.ok, result.message, dict(result.metadata)

    async def stream(self) -> None:
        """20 Hz stylus frames at ``self.tip`` (reference frame), like tracker-server publishes them."""
        stylus = Stylus.__new__(Stylus)
        stylus.orientation = np.eye(3)
        rng = np.random.default_rng(0)
        while True:
            if self.visible:
                pose = stylus.pose_for_tip(self.tip + rng.normal(0, 0.05, 3))
                self.tracker.broadcast(transform_message("StylusToReference", pose))
                self.tracker.broadcast(transform_message("ReferenceToTracker", np.eye(4)))
            await asyncio.sleep(0.05)

    def latest(self, type_: str, device: str) -> Message | None:
        for msg in reversed(self.received):
            if msg.type == type_ and msg.device_name == device:
                return msg
        return None


@pytest.fixture
async def harness(config: ServiceConfig, igtl_peers: Path) -> AsyncIterator[Harness]:
    tracker = IgtlServer("127.0.0.1", 0)
    await tracker.start()
    service_config = replace(
        config,
        tracker=Endpoint("127.0.0.1", tracker.port),
        server=Endpoint("127.0.0.1", 0),
        panel=Endpoint("127.0.0.1", 0),
        collection=replace(config.collection, timeout_s=2.0),
    )
    service = RegistrationService(service_config)
    await service.start()
    h = Harness(service, tracker)
    h.igtl_peers = igtl_peers
    await h.client.start()
    await h.client.wait_connected(5)
    streamer = asyncio.get_running_loop().create_task(h.stream())
    try:
        yield h
    finally:
        streamer.cancel()
        await asyncio.gather(streamer, return_exceptions=True)
        await h.client.close()
        await service.stop()
        await tracker.close()


async def run_peer(*argv: object) -> str:
    proc = await asyncio.create_subprocess_exec(
        *map(str, argv), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT
    )
    out, _ = await asyncio.wait_for(proc.communicate(), 30)
    return out.decode(errors="replace")


async def test_outputs_arrive_on_connect(harness: Harness) -> None:
    await wait_until(lambda: harness.latest("STRING", "RegistrationReport") is not None)
    report = harness.latest("STRING", "RegistrationReport")
    assert report is not None
    assert json.loads(report.body.text)["status"] == "failed"  # type: ignore[union-attr]
    assert harness.latest("POINT", "CollectedLandmarks") is None  # no points yet: no (empty) list
    assert harness.latest("TRANSFORM", "ReferenceToRas") is None  # nothing registered yet


async def test_point_and_polydata_inputs_validated(harness: Harness) -> None:
    workflow = harness.service.workflow
    two = PointBody((PointElement("A", (0, 0, 0)), PointElement("B", (10, 0, 0))))
    await harness.client.send(Message("POINT", "PlannedLandmarks", two, header_version=2))
    await wait_until(
        lambda: any(m.type == "STATUS" and m.device_name == "PlannedLandmarks" for m in harness.received)
    )
    status = next(m for m in harness.received if m.type == "STATUS")
    assert status.body.code != 1 and "at least 3" in status.body.text  # type: ignore[union-attr]
    assert workflow.state.planned is None
    assert any("PlannedLandmarks" in w for w in workflow.report()["warnings"])

    mesh = load_mesh(BUNDLED_FEMUR)
    planned = spread_points(np.asarray(mesh.vertices), 4)
    body = PointBody(tuple(PointElement(f"P{i}", tuple(p), "Selected") for i, p in enumerate(planned)))
    await harness.client.send(Message("POINT", "PlannedLandmarks", body, header_version=2))
    await wait_until(lambda: workflow.state.planned is not None)
    assert workflow.state.planned is not None and workflow.state.planned.labels == ("P0", "P1", "P2", "P3")

    source_before = workflow.state.model.source if workflow.state.model else None
    lines_only = PolyDataBody(np.array([[0, 0, 0], [1, 0, 0]], dtype=float), lines=((0, 1),))
    await harness.client.send(Message("POLYDATA", "Model", lines_only, header_version=2))
    await wait_until(
        lambda: sum(m.type == "STATUS" and m.device_name == "Model" for m in harness.received) >= 1
    )
    assert (workflow.state.model.source if workflow.state.model else None) == source_before

    polydata = PolyDataBody(
        np.asarray(mesh.vertices), polygons=tuple(tuple(t) for t in np.asarray(mesh.triangles))
    )
    await harness.client.send(Message("POLYDATA", "Model", polydata, header_version=2))
    await wait_until(
        lambda: workflow.state.model is not None and workflow.state.model.source == "POLYDATA Model", 15
    )
    assert workflow.state.model is not None and len(workflow.state.model.triangles) == len(mesh.triangles)


async def test_an_input_whose_handling_fails_unexpectedly_is_still_answered(
    harness: Harness, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A defect while applying an input (here: the plan step raising) is answered with a STATUS, not silence."""
    workflow = harness.service.workflow

    def broken(*args: object) -> None:
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(workflow, "set_planned", broken)
    body = PointBody(tuple(PointElement(f"P{i}", (i * 10.0, 0.0, 5.0 * i * i)) for i in range(4)))
    await harness.client.send(Message("POINT", "PlannedLandmarks", body, header_version=2))
    await wait_until(
        lambda: any(m.type == "STATUS" and m.device_name == "PlannedLandmarks" for m in harness.received)
    )
    status = next(m for m in harness.received if m.type == "STATUS" and m.device_name == "PlannedLandmarks")
    assert status.body.code == 10 and status.body.error_name == "InputRejected"  # type: ignore[union-attr]
    assert "internal error" in status.body.text and "ZeroDivisionError" in status.body.text  # type: ignore[union-attr]
    assert workflow.state.planned is None
    ok, _, _ = await harness.command("GetStatus")  # the connection goes on
    assert ok


async def test_commands_both_forms_and_collection_over_the_wire(harness: Harness) -> None:
    ok, message, meta = await harness.command("GetStatus")
    assert ok and meta["Step"] in ("setup", "ready_to_collect")
    ok, message, _ = await harness.command("GetStatus", legacy=True)
    assert ok and "step" in message
    ok, message, _ = await harness.command("Frobnicate", legacy=True)
    assert not ok and "Unknown command" in message
    ok, message, meta = await harness.command("Frobnicate")
    assert not ok and "Unknown command" in message

    mesh = load_mesh(BUNDLED_FEMUR)
    vertices = np.asarray(mesh.vertices)
    planned = spread_points(vertices, 4)
    body = PointBody(tuple(PointElement(f"P{i}", tuple(p), "Selected") for i, p in enumerate(planned)))
    await harness.client.send(Message("POINT", "PlannedLandmarks", body, header_version=2))
    await wait_until(lambda: harness.service.workflow.state.planned is not None)

    harness.visible = False
    await asyncio.sleep(0.7)
    ok, message, _ = await harness.command("CollectLandmark", Index=1)
    assert not ok and "not updated" in message
    harness.visible = True
    await asyncio.sleep(0.3)
    for i, point in enumerate(planned, start=1):
        harness.tip = (np.linalg.inv(TRUE_REFERENCE_TO_RAS) @ np.r_[point, 1])[:3]
        ok, message, meta = await harness.command("CollectLandmark", legacy=i % 2 == 0, Index=i)
        assert ok, message
    ok, message, meta = await harness.command("RegisterLandmarks")
    assert ok, message
    assert float(meta["FRE"]) < 0.5
    await wait_until(lambda: harness.latest("TRANSFORM", "ReferenceToRas") is not None)
    transform = harness.latest("TRANSFORM", "ReferenceToRas")
    assert transform is not None and transform.metadata["RegistrationStatus"] == "ok"
    np.testing.assert_allclose(transform.body.matrix, TRUE_REFERENCE_TO_RAS, atol=0.05 * 10)  # type: ignore[union-attr]
    points = harness.latest("POINT", "CollectedLandmarks")
    await wait_until(lambda: len(harness.latest("POINT", "CollectedLandmarks").body.points) == 4)  # type: ignore[union-attr]

    late: list[Message] = []
    second = IgtlClient("127.0.0.1", harness.service.server.port, on_message=late.append)
    await second.start()
    try:
        await wait_until(
            lambda: any(m.type == "TRANSFORM" and m.device_name == "ReferenceToRas" for m in late)
        )
        got = next(m for m in late if m.type == "TRANSFORM" and m.device_name == "ReferenceToRas")
        assert got.header_version == 2 and "RegistrationRMS" in got.metadata
    finally:
        await second.close()
    assert points is not None and TIP[2] == -160.0

    # The reference C++ library (header v1 client) receives the current outputs with valid CRCs.
    output = await run_peer(
        harness.igtl_peers / "igtl_recv_count",
        "127.0.0.1",
        str(harness.service.server.port),
        "0",
        "--duration-s",
        "1.0",
    )
    lines = [line for line in output.splitlines() if line.startswith("#")]
    cpp_line = next(line for line in lines if 'device="ReferenceToRas"' in line)
    assert "type=TRANSFORM" in cpp_line and "crc=ok" in cpp_line.lower() and "hv=1" in cpp_line
    m34 = np.array([float(v) for v in cpp_line.split("m34=")[1].split()[0].split(",")]).reshape(3, 4)
    np.testing.assert_allclose(m34, TRUE_REFERENCE_TO_RAS[:3], atol=0.5)
    assert any('type=POINT device="CollectedLandmarks"' in line and "points=4" in line for line in lines)
    assert any('type=STRING device="RegistrationReport"' in line for line in lines), output
    assert "exit=0" in output.splitlines()[-1]


async def test_malformed_commands_fail_under_their_id(harness: Harness) -> None:
    from protocols.igtl.codec import CommandBody, StringBody

    broken = Message(
        "COMMAND",
        "command",
        CommandBody(41, "CollectLandmark", '<Command Name="CollectLandmark" Index='),
        header_version=2,
    )
    reply = await harness.client.request(broken, timeout=10)
    command_id, result = parse_command_reply(reply)
    assert command_id == 41 and not result.ok and "parse" in (result.error + result.message).lower()

    legacy = Message("STRING", "CMD_42", StringBody("<NotACommand/>"))
    reply = await harness.client.request(legacy, timeout=10)
    command_id, result = parse_command_reply(reply)
    assert command_id == 42 and reply.device_name == "ACK_42" and not result.ok
    assert harness.service.workflow.state.landmarks == {}


async def test_inputs_from_the_reference_cpp_library(harness: Harness) -> None:
    workflow = harness.service.workflow
    port = str(harness.service.server.port)
    send = harness.igtl_peers / "igtl_send"
    # The library's POINT carries 2 points: too few for a plan, refused with nothing changed.
    await run_peer(
        send, "127.0.0.1", port, "--types", "POINT", "--device", "PlannedLandmarks", "--count", "1"
    )
    await wait_until(lambda: any("PlannedLandmarks" in w for w in workflow.report()["warnings"]))
    assert workflow.state.planned is None
    # Its POLYDATA is a unit cube of 6 quads: accepted and fan-triangulated into 12 triangles.
    await run_peer(send, "127.0.0.1", port, "--types", "POLYDATA", "--device", "Model", "--count", "1")
    await wait_until(
        lambda: workflow.state.model is not None and workflow.state.model.source == "POLYDATA Model", 10
    )
    assert workflow.state.model is not None
    assert workflow.state.model.vertices.shape == (8, 3) and workflow.state.model.triangles.shape == (12, 3)
