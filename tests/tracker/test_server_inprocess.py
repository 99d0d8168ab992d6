"""tracker-server core in one process: scripted NDI peer -> TrackerServer -> real IgtlClient sockets.

Checks the PLUS publishing rules (v1 until the client speaks v2, metadata, invalid tools not sent) and the
commands. The end-to-end tests with the simulator and the C++ receiver are in test_end_to_end.py.
"""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

import numpy as np
import pytest
from support import wait_until

from protocols.igtl.client import IgtlClient
from protocols.igtl.codec import Message, TransformBody
from protocols.igtl.commands import build_command_message, parse_command_reply
from tracker_server.config import TrackerConfig, config_from_mapping
from tracker_server.server import TrackerServer

from .helpers import ScriptedNdiPeer

pytestmark = pytest.mark.timeout(30)

NAMES = ["StylusToTracker", "ReferenceToTracker", "StylusToReference", "StylusTipToReference"]


def _config(rom_dir: Path, send_invalid: bool = False) -> TrackerConfig:
    return config_from_mapping(
        {
            "device": {"url": "serial:///dev/ttyUSB0?baud=115200", "rate_hz": 50},
            "tools": [
                {"id": "Stylus", "rom_file": "roms/stylus.rom"},
                {"id": "Reference", "rom_file": "roms/reference.rom"},
            ],
            "coordinate_definitions": [
                {"from": "StylusTip", "to": "Stylus", "matrix": np.diag([1.0, 1, 1, 1]).tolist()},
            ],
            "server": {"listening_port": 0, "transform_names": NAMES, "send_invalid": send_invalid},
        },
        base_dir=rom_dir.parent,
    )


class Collector:
    def __init__(self) -> None:
        self.messages: list[Message] = []

    def __call__(self, msg: Message) -> None:
        self.messages.append(msg)

    def transforms(self, name: str) -> list[Message]:
        return [m for m in self.messages if m.type == "TRANSFORM" and m.device_name == name]


async def test_v1_v2_metadata_hidden_tool_and_return(rom_dir: Path) -> None:
    config = _config(rom_dir)
    peer = ScriptedNdiPeer(config.device.url, main_types=[2, 1])
    server = TrackerServer(config, transport=peer)
    await server.start()
    v2, v1 = Collector(), Collector()
    client_v2 = IgtlClient("127.0.0.1", server.port, on_message=v2, send_v2_hello=True)
    client_v1 = IgtlClient("127.0.0.1", server.port, on_message=v1, send_v2_hello=False)
    try:
        await client_v2.start()
        await client_v1.start()
        await wait_until(
            lambda: len(v2.transforms("StylusToTracker")) >= 5 and len(v1.transforms("StylusToTracker")) >= 5
        )
        # Reference hidden: nothing that depends on it is sent, to any client.
        for collector in (v1, v2):
            for name in ("ReferenceToTracker", "StylusToReference", "StylusTipToReference"):
                assert collector.transforms(name) == []
        latest = v2.transforms("StylusToTracker")[-1]
        assert latest.header_version == 2
        assert latest.metadata == {"TransformStatus": "OK", "TransformValid": "1"}
        assert isinstance(latest.body, TransformBody)
        np.testing.assert_allclose(latest.body.matrix[:3, 3], [10, 20, -900], atol=1e-4)
        assert all(m.header_version == 1 and not m.metadata for m in v1.transforms("StylusToTracker"))

        peer.hidden.clear()
        await wait_until(lambda: len(v2.transforms("StylusTipToReference")) >= 3)
        chained = v2.transforms("StylusToReference")[-1]
        assert chained.metadata["TransformValid"] == "1"
        np.testing.assert_allclose(chained.body.matrix[:3, 3], [-10, 0, 0], atol=1e-4)
        # Same frame -> same timestamp for every name (PLUS §2.2).
        stamp = chained.timestamp
        assert any(abs(m.timestamp - stamp) < 1e-6 for m in v2.transforms("StylusToTracker"))

        peer.hidden.add(1)
        await asyncio.sleep(0.1)  # a reply already in flight may still carry the stylus
        count = len(v2.transforms("StylusToTracker"))
        await asyncio.sleep(0.3)
        assert len(v2.transforms("StylusToTracker")) == count
        await wait_until(lambda: len(v2.transforms("ReferenceToTracker")) > 10)
        assert all(m.metadata["TransformValid"] == "1" for m in v2.messages if m.type == "TRANSFORM")
    finally:
        await client_v1.close()
        await client_v2.close()
        await server.close()


async def test_send_invalid_sends_identity_with_status(rom_dir: Path) -> None:
    config = _config(rom_dir, send_invalid=True)
    peer = ScriptedNdiPeer(config.device.url, main_types=[2, 1])
    server = TrackerServer(config, transport=peer)
    await server.start()
    got = Collector()
    got_v1 = Collector()
    client = IgtlClient("127.0.0.1", server.port, on_message=got, send_v2_hello=True)
    client_v1 = IgtlClient("127.0.0.1", server.port, on_message=got_v1, send_v2_hello=False)
    try:
        await client.start()
        await client_v1.start()
        await wait_until(
            lambda: len([m for m in got.transforms("StylusToReference") if m.header_version == 2]) >= 2
        )
        invalid = [m for m in got.transforms("StylusToReference") if m.header_version == 2][-1]
        assert invalid.metadata == {"TransformStatus": "OUT_OF_VIEW", "TransformValid": "0"}
        np.testing.assert_array_equal(invalid.body.matrix, np.eye(4))
        # a v1 client cannot see a status, so it never gets the identity of an invalid pose
        await wait_until(lambda: len(got_v1.transforms("StylusToTracker")) > 5)  # valid: the stylus is seen
        assert got_v1.transforms("StylusToReference") == []  # invalid: the reference is hidden
    finally:
        await client.close()
        await client_v1.close()
        await server.close()


async def test_commands(rom_dir: Path) -> None:
    config = _config(rom_dir)
    peer = ScriptedNdiPeer(config.device.url, main_types=[2, 1])
    server = TrackerServer(config, transport=peer)
    await server.start()
    client = IgtlClient("127.0.0.1", server.port, send_v2_hello=True)
    try:
        await client.start()
        await client.wait_connected(5)
        ids = itertools.count(1)

        async def ask(name: str, attributes: dict[str, str] | None = None, legacy: bool = False):
            reply = await client.request(build_command_message(name, attributes, next(ids), legacy=legacy), 5)
            return parse_command_reply(reply)[1]

        result = await ask("RequestChannelIds")
        assert result.ok and result.message == "TrackerStream"
        assert (await ask("RequestChannelIds", legacy=True)).message == "TrackerStream"
        assert (await ask("RequestDeviceIds")).message == "TrackerDevice"
        assert (await ask("RequestDeviceIds", {"DeviceType": "VirtualCapture"})).message == ""
        version = await ask("Version")
        assert version.ok and version.metadata["IGTLHeaderVersion"] == "2"

        got = await ask("GetTransform", {"TransformName": "StylusTipToStylus"})
        assert got.ok and got.metadata["persistent"] == "TRUE"
        assert got.metadata["StylusTipToStylus"].split() == [
            "1",
            "0",
            "0",
            "0",
            "0",
            "1",
            "0",
            "0",
            "0",
            "0",
            "1",
            "0",
            "0",
            "0",
            "0",
            "1",
        ]
        assert not (await ask("GetTransform", {"TransformName": "NeedleToTracker"})).ok

        value = "1 0 0 0 0 1 0 0 0 0 1 -88.5 0 0 0 1"
        updated = await ask(
            "UpdateTransform", {"TransformName": "StylusTipToStylus", "TransformValue": value}
        )
        assert updated.ok
        got = await ask("GetTransform", {"TransformName": "StylusTipToStylus"})
        assert got.metadata["StylusTipToStylus"].split()[11] == "-88.5"
        # Bad input is refused and changes nothing.
        bad = await ask("UpdateTransform", {"TransformName": "StylusTipToStylus", "TransformValue": "1 2 3"})
        assert not bad.ok and "16 numbers" in bad.error or "4x4" in bad.error
        refused = await ask("UpdateTransform", {"TransformName": "StylusToTracker", "TransformValue": value})
        assert not refused.ok and "measured" in refused.error
        assert (await ask("GetTransform", {"TransformName": "StylusTipToStylus"})).metadata[
            "StylusTipToStylus"
        ].split()[11] == "-88.5"

        loop_maker = await ask(
            "UpdateTransform", {"TransformName": "StylusToReference", "TransformValue": value}
        )
        assert not loop_maker.ok and "second route" in loop_maker.error
        new_frame = await ask(
            "UpdateTransform", {"TransformName": "NeedleTipToStylus", "TransformValue": value}
        )
        assert new_frame.ok
        assert (await ask("GetTransform", {"TransformName": "NeedleTipToStylus"})).metadata[
            "persistent"
        ] == "TRUE"
        assert not (await ask("SaveConfig")).ok
        await wait_until(lambda: server.frames_received > 0)
        status = await ask("GetStatus")
        assert status.ok and status.metadata["state"] == "tracking"
        assert status.metadata["StylusStatus"] == "OK"
        unknown = await ask("Frobnicate")
        assert not unknown.ok and "Unknown command" in unknown.error
    finally:
        await client.close()
        await server.close()
