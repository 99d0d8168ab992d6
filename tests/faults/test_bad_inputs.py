"""Every rejected message gets a reply with the reason, and bad input changes nothing: non-UTF-8 command text,
NaN/inf and absurd coordinates, malformed attribute values, unknown attributes, and a Reset or a model whose
journal record or file cannot be written. Real processes throughout.
"""

from __future__ import annotations

import math
import resource
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bench.faults.harness import IgtlPeer, Stack, command_content, raw_message
from protocols.igtl.codec import Message, PolyDataBody, StatusBody, encode_message
from protocols.igtl.commands import reply_key
from registration_service.config import BUNDLED_FEMUR
from registration_service.io.mesh import load_mesh

pytestmark = pytest.mark.timeout(120)

POINT = struct.Struct(">64s32s4B3ff20s")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = Stack(tmp_path_factory.mktemp("bad"), link="tcp")
    yield s
    s.close()


def _points(*xyz: tuple[float, float, float]) -> bytes:
    return b"".join(
        POINT.pack(f"P{i}".encode(), b"Landmark", 255, 0, 0, 255, x, y, z, 1.0, b"")
        for i, (x, y, z) in enumerate(xyz)
    )


def _status_after(peer: IgtlPeer, data: bytes, device: str) -> StatusBody:
    peer.received.clear()
    peer.send(data)
    reply = peer.wait_for(lambda m: m.type == "STATUS" and m.device_name == device, 10)
    assert reply is not None and isinstance(reply.body, StatusBody), f"no STATUS answer for {device}"
    return reply.body


@pytest.mark.parametrize("port_name", ["tracker", "registration"])
def test_non_utf8_command_text_gets_a_fail_reply(stack: Stack, port_name: str) -> None:
    port = stack.tracker_port if port_name == "tracker" else stack.registration_port
    with IgtlPeer(port) as peer:
        bad = b'<Command Name="GetStatus" Note="\xff\xfe\xc3" />'
        peer.send(raw_message("COMMAND", "command", command_content(41, "GetStatus", bad)))
        reply = peer.wait_for(lambda m: reply_key(m) == ("v3", 41), 5)
        assert reply is not None, "no reply to a non-UTF-8 COMMAND"
        assert reply.metadata["Status"] == "FAIL" and "utf-8" in reply.metadata["Error"].lower()
        # Legacy CMD_ STRING with the same bytes, declared UTF-8 (MIBenum 106).
        peer.send(raw_message("STRING", "CMD_42", struct.pack(">HH", 106, len(bad)) + bad))
        reply = peer.wait_for(lambda m: reply_key(m) == ("legacy", 42), 5)
        assert reply is not None, "no reply to a non-UTF-8 CMD_ STRING"
        assert b'Status="FAIL"' in reply.body.text.encode() and "utf-8" in reply.body.text.lower()  # type: ignore[union-attr]
        assert peer.command("GetStatus")[0] is True  # the connection goes on


def test_nan_inf_and_absurd_points_are_rejected_with_a_status(stack: Stack) -> None:
    with IgtlPeer(stack.registration_port) as slicer:
        before = slicer.command("GetStatus")[2]
        for bad in (math.nan, math.inf, -math.inf):
            status = _status_after(
                slicer,
                raw_message("POINT", "PlannedLandmarks", _points((bad, 0, 0), (10, 0, 0), (0, 10, 0))),
                "PlannedLandmarks",
            )
            assert status.code != 1 and ("finite" in status.text or "NaN" in status.text), status
        status = _status_after(
            slicer,
            raw_message(
                "POINT", "PlannedLandmarks", _points((3e38, 0, 0), (10, 0, 0), (0, 10, 0), (0, 0, 10))
            ),
            "PlannedLandmarks",
        )
        assert status.code != 1 and "coordinates must lie within" in status.text, status
        after = slicer.command("GetStatus")[2]
    assert after["PlannedLandmarks"] == before["PlannedLandmarks"]
    plan = stack.inputs / "far.csv"
    plan.write_text("label,x,y,z\nA,3e38,0,0\nB,10,0,0\nC,0,10,0\n")
    with IgtlPeer(stack.registration_port) as peer:
        ok, text, _, _ = peer.command("SetPlannedLandmarks", {"File": str(plan)})
        assert ok is False and "coordinates must lie within" in text


@pytest.mark.parametrize("value", [" 1", "1 ", "+1", "0x1", "1.0", "1e0", "01", "99999999999", "١", ""])
def test_integer_attributes_are_read_strictly(stack: Stack, value: str) -> None:
    with IgtlPeer(stack.registration_port) as peer:
        for command, attributes in (
            ("CollectLandmark", {"Index": value}),
            ("DeletePoint", {"Group": "Surface", "Index": value}),
            ("RegisterSurface", {"MaxIterations": value}),
        ):
            ok, text, _, _ = peer.command(command, attributes)
            assert ok is False and ("Index" in text or "MaxIterations" in text), (command, value, text)
            assert any(w in text for w in ("integer", "empty", "spaces")), (command, value, text)


def test_other_attribute_classes_are_read_strictly(stack: Stack) -> None:
    with IgtlPeer(stack.registration_port) as peer:
        for command, attributes, reason in (
            ("StartSurfaceSampling", {"MinDistanceMm": " 5"}, "spaces"),
            ("StartSurfaceSampling", {"MinDistanceMm": "5mm"}, "number"),
            ("StartSurfaceSampling", {"MinDistanceMm": "0x5"}, "number"),
            ("StartSurfaceSampling", {"MinDistanceMm": "inf"}, "finite"),
            ("RegisterSurface", {"Robust": "maybe"}, "true/false"),
            ("DeletePoint", {"Group": " Surface", "Index": "1"}, "spaces"),
            ("CollectLandmark", {"Index": "1", "Extra": "x"}, "unknown attribute"),
        ):
            ok, text, _, _ = peer.command(command, attributes)
            assert ok is False and reason in text, (command, attributes, text)
        # Duplicated attributes never reach a command: the XML itself is refused, under its id.
        xml = b'<Command Name="CollectLandmark" Index="1" Index="2" />'
        peer.send(raw_message("COMMAND", "command", command_content(90, "CollectLandmark", xml)))
        reply = peer.wait_for(lambda m: reply_key(m) == ("v3", 90), 5)
        assert reply is not None and reply.metadata["Status"] == "FAIL"
    with IgtlPeer(stack.tracker_port) as peer:
        ok, text, _, _ = peer.command("GetTransform", {"TransformName": "StylusToTracker", "Bogus": "1"})
        assert ok is False and "unknown attribute Bogus" in text
        ok, text, _, _ = peer.command("GetStatus", {"Verbose": "1"})
        assert ok is False and "unknown attribute Verbose" in text
        ok, text, _, _ = peer.command(
            "UpdateTransform",
            {"TransformName": "NeedleToStylus", "TransformValue": "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 0x1"},
        )
        assert ok is False and "TransformValue" in text


def test_reset_is_refused_when_its_journal_record_cannot_be_written(stack: Stack) -> None:
    """The file-size limit of the running service set to the journal's size: every further write fails (as
    on a full disk or a folder that cannot be written; root ignores permissions, not this limit)."""
    assert stack.registration is not None
    pid = stack.registration.pid
    with IgtlPeer(stack.registration_port) as peer:
        before = peer.command("GetStatus")[2]
        folder = Path(before["SessionDir"])
        journal = folder / "journal.jsonl"
        content = journal.read_bytes()
        sessions = sorted(p.name for p in folder.parent.iterdir() if p.is_dir())
        _, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (max(len(content), 1), hard))  # the soft limit only
        try:
            ok, text, _, _ = peer.command("Reset")
        finally:
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (hard, hard))
        assert ok is False and "nothing changed" in text, text
        after = peer.command("GetStatus")[2]
        assert after["Session"] == before["Session"]
        assert journal.read_bytes() == content
        assert sorted(p.name for p in folder.parent.iterdir() if p.is_dir()) == sessions
        ok, text, meta, _ = peer.command("Reset")
        assert ok, text
        assert meta["PreviousSession"] == before["Session"]
        assert journal.read_bytes().rstrip().endswith(b'"type":"session_closed"}')


def test_a_model_is_answered_when_its_side_file_cannot_be_written(stack: Stack) -> None:
    """POLYDATA Model while the session folder cannot take the model's file: a STATUS with the reason, the
    model and journal unchanged, no partial file left; the same model is accepted once the folder can be
    written again."""
    assert stack.registration is not None
    pid = stack.registration.pid
    mesh = load_mesh(BUNDLED_FEMUR)
    vertices = np.asarray(mesh.vertices) + np.array([2.0, -1.0, 4.0])
    model = Message(
        "POLYDATA", "Model", PolyDataBody(vertices, polygons=np.asarray(mesh.triangles)), header_version=2
    )
    with IgtlPeer(stack.registration_port) as slicer:
        before = slicer.command("GetStatus")[2]
        folder = Path(before["SessionDir"])
        journal = folder / "journal.jsonl"
        content = journal.read_bytes()
        files = sorted(p.name for p in folder.iterdir())
        _, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (max(len(content), 1), hard))
        try:
            status = _status_after(slicer, encode_message(model), "Model")
        finally:
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (hard, hard))
        assert status.code != 1 and status.error_name == "InputRejected", status
        assert "nothing changed" in status.text and "could not save the model" in status.text, status.text
        after = slicer.command("GetStatus")[2]
        assert after["Model"] == before["Model"] and after["Session"] == before["Session"]
        assert journal.read_bytes()[: len(content)] == content
        assert b'"model_set"' not in journal.read_bytes()[len(content) :]
        left = sorted(p.name for p in folder.iterdir())
        assert not [name for name in left if name.endswith(".tmp")], left
        assert [n for n in left if n.startswith("model-")] == [n for n in files if n.startswith("model-")]
        status = _status_after(slicer, encode_message(model), "Model")
        assert status.code == 1, status
        assert slicer.command("GetStatus")[2]["Model"] == "POLYDATA Model"
