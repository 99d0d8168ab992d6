"""Authorization against the real processes: a client from a non-allowed address (127.0.0.2 stands in for
another computer; Linux routes all of 127/8 to the loopback interface) can stream but is refused every
state change; a loopback client (as 3D Slicer on the same computer) needs no configuration; the shared
secret and --allow open the door, and the secret never reaches a log or a journal.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bench.faults.harness import IgtlPeer, Stack
from protocols.igtl.codec import (
    Message,
    PointBody,
    PointElement,
    PolyDataBody,
    StatusBody,
    StringBody,
    TransformBody,
    encode_message,
)
from protocols.igtl.commands import build_command_message, parse_command_reply, reply_key
from registration_service.commands import COMMANDS, READ_ONLY
from registration_service.config import BUNDLED_FEMUR
from registration_service.io.mesh import load_mesh

pytestmark = pytest.mark.timeout(120)

REMOTE = "127.0.0.2"
SECRET = "correct horse battery staple"
PLAN = np.array([[-30.0, 12.0, -140.0], [-20.0, 40.0, -150.0], [-40.0, 30.0, -120.0], [-25.0, 20.0, -160.0]])
# A valid value for each attribute a state-changing command may need, so that only access can refuse it.
ATTRIBUTES: dict[str, dict[str, str]] = {
    "SelectTools": {"Pointer": "StylusToReference"},
    "SetModel": {"File": str(BUNDLED_FEMUR)},
    "SetPlannedLandmarks": {"File": "plan.csv"},
    "CollectLandmark": {"Index": "1"},
    "DeletePoint": {"Group": "Surface", "Index": "1"},
    "ClearPoints": {"Group": "All"},
    "StartSurfaceSampling": {"MinDistanceMm": "5"},
}


def _plan_message() -> Message:
    points = tuple(PointElement(f"P-{i}", tuple(p), "Selected") for i, p in enumerate(PLAN, 1))  # type: ignore[arg-type]
    return Message("POINT", "PlannedLandmarks", PointBody(points), header_version=2)


def _model_message() -> Message:
    mesh = load_mesh(BUNDLED_FEMUR)
    body = PolyDataBody(np.asarray(mesh.vertices) + 3.0, polygons=np.asarray(mesh.triangles))
    return Message("POLYDATA", "Model", body, header_version=2)


def _answer(peer: IgtlPeer, message: Message) -> StatusBody:
    """Send an input and return the STATUS that answers it (not an earlier one)."""
    peer.received.clear()
    peer.send(message)
    reply = peer.wait_for(lambda m: m.type == "STATUS" and m.device_name == message.device_name, 15)
    assert reply is not None and isinstance(reply.body, StatusBody), f"no STATUS for {message.device_name}"
    return reply.body


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = Stack(tmp_path_factory.mktemp("access"), link="tcp")
    (s.inputs / "plan.csv").write_text(
        "label,x,y,z\n" + "".join(f"Q{i},{x},{y},{z}\n" for i, (x, y, z) in enumerate(PLAN))
    )
    yield s
    s.close()


def test_a_remote_client_streams_but_every_state_change_is_refused(stack: Stack) -> None:
    with IgtlPeer(stack.registration_port) as local:
        ok, _, before, _ = local.command("GetStatus")
        assert ok
    with IgtlPeer(stack.tracker_port, source=REMOTE) as remote:
        # Streaming out is open: tracker poses arrive.
        pose = remote.wait_for(lambda m: m.type == "TRANSFORM" and isinstance(m.body, TransformBody), 10)
        assert pose is not None
        ok, _, meta, _ = remote.command("GetStatus")
        assert ok and meta["state"] in ("tracking", "connecting")
        for legacy in (False, True):
            ok, text, _, _ = remote.command(
                "UpdateTransform",
                {"TransformName": "NeedleToStylus", "TransformValue": "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"},
                legacy=legacy,
            )
            assert ok is False and "may not change state" in text, text
        # The rule fails closed: a command it does not know as read-only (a future one) is refused too.
        for legacy in (False, True):
            ok, text, _, _ = remote.command("ResetTracker", {"Hard": "1"}, legacy=legacy)
            assert ok is False and "may not change state" in text, text
        for name in ("RequestChannelIds", "RequestDeviceIds", "Version"):
            ok, text, _, _ = remote.command(name)
            assert ok, (name, text)

    with IgtlPeer(stack.registration_port, source=REMOTE) as remote:
        # The current outputs are sent on connect, to anyone.
        assert remote.wait_for(lambda m: m.type == "STRING" and m.device_name == "RegistrationReport", 10)
        for name in ("GetStatus", "GetReport"):
            ok, _, _, _ = remote.command(name)
            assert ok, name
        for name in sorted(set(COMMANDS) - READ_ONLY):
            for legacy in (False, True):
                ok, text, _, _ = remote.command(name, ATTRIBUTES.get(name), legacy=legacy)
                assert ok is False, (name, legacy, text)
                assert f"{REMOTE} may not change state" in text, (name, text)
        status = _answer(remote, _plan_message())
        assert (
            status.code == 5 and status.error_name == "AccessDenied" and "may not change state" in status.text
        )
        status = _answer(remote, _model_message())
        assert status.code == 5 and "may not change state" in status.text

    with IgtlPeer(stack.registration_port) as local:
        ok, _, after, _ = local.command("GetStatus")
    for key in ("Session", "Step", "Model", "PlannedLandmarks", "Landmarks", "SurfacePoints", "Pointer"):
        assert after[key] == before[key], key
    assert "refused" in (stack.registration.log() if stack.registration else "")


def test_a_loopback_client_needs_no_configuration(stack: Stack) -> None:
    with IgtlPeer(stack.registration_port) as slicer:
        ok, text, meta, _ = slicer.command("SetPlannedLandmarks", {"File": str(stack.inputs / "plan.csv")})
        assert ok, text
        status = _answer(slicer, _plan_message())
        assert status.code == 1, status
        ok, _, meta, _ = slicer.command("GetStatus")
        assert ok and meta["PlannedLandmarks"] == "4"
    with IgtlPeer(stack.tracker_port) as slicer:
        ok, text, _, _ = slicer.command(
            "UpdateTransform",
            {"TransformName": "NeedleToStylus", "TransformValue": "1 0 0 0 0 1 0 0 0 0 1 5 0 0 0 1"},
        )
        assert ok, text
        for name in ("RequestChannelIds", "GetStatus"):
            ok, text, _, _ = slicer.command(name)
            assert ok, (name, text)
        ok, text, _, _ = slicer.command("ResetTracker")  # unknown, not refused: answered as unknown
        assert ok is False and "may not change state" not in text and "nknown" in text, text


@pytest.fixture
def secret_stack(tmp_path: Path) -> Iterator[Stack]:
    work = tmp_path
    secret_file = work / "secret"
    secret_file.write_text(SECRET + "\n")
    secret_file.chmod(0o600)
    s = Stack(
        work / "stack",
        link="tcp",
        tracker_args=["--secret-file", str(secret_file)],
        registration_args=["--secret-file", str(secret_file), "--allow", "127.0.0.3/32"],
    )
    yield s
    s.close()


def test_an_input_right_behind_the_secret_command_is_admitted_in_order(secret_stack: Stack) -> None:
    """The secret command and the POINT in one write, the POINT sent before the command's reply: access
    follows message order, so the input is judged after the command that authenticated the connection."""
    for secret, accepted in (("guess", False), (SECRET, True)):
        with IgtlPeer(secret_stack.registration_port, source=REMOTE) as remote:
            command = build_command_message(
                "SelectTools", {"Pointer": "StylusToReference", "Secret": secret}, 7
            )
            remote.received.clear()
            remote.send(encode_message(command) + encode_message(_plan_message()))
            reply = remote.wait_for(lambda m: reply_key(m) == ("v3", 7), 15)
            assert reply is not None, "no reply to the command"
            _, result = parse_command_reply(reply)
            assert result.ok is accepted, result
            status = remote.wait_for(lambda m: m.type == "STATUS" and m.device_name == "PlannedLandmarks", 15)
            assert status is not None and isinstance(status.body, StatusBody), "no STATUS for the POINT"
            if accepted:
                assert status.body.code == 1, status.body
            else:
                assert status.body.code == 5 and "may not change state" in status.body.text, status.body
            # A later input on the same connection is judged the same way.
            assert _answer(remote, _plan_message()).code == (1 if accepted else 5)


def test_the_secret_and_allowed_networks_open_state_changes(secret_stack: Stack) -> None:
    stack = secret_stack
    try:
        with IgtlPeer(stack.registration_port, source=REMOTE) as remote:
            ok, text, _, _ = remote.command(
                "SelectTools", {"Pointer": "StylusToReference", "Secret": "guess"}
            )
            assert ok is False and "wrong" in text, text
            # Before any secret, an input is refused ...
            assert _answer(remote, _plan_message()).code == 5
            ok, text, _, _ = remote.command("SelectTools", {"Pointer": "StylusToReference", "Secret": SECRET})
            assert ok, text
            # ... after it, the same connection may change state without repeating it.
            assert _answer(remote, _plan_message()).code == 1
            ok, text, _, _ = remote.command("ClearPoints", {"Group": "All"})
            assert ok, text
        with IgtlPeer(stack.registration_port, source=REMOTE) as again:  # a new connection starts over
            ok, text, _, _ = again.command("ClearPoints", {"Group": "All"})
            assert ok is False
        with IgtlPeer(stack.registration_port, source="127.0.0.3") as allowed:
            ok, text, _, _ = allowed.command("ClearPoints", {"Group": "All"})
            assert ok, text
        with IgtlPeer(stack.tracker_port, source=REMOTE) as remote:
            value = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
            ok, text, _, _ = remote.command(
                "UpdateTransform", {"TransformName": "NeedleToStylus", "TransformValue": value}
            )
            assert ok is False
            ok, text, _, _ = remote.command(
                "UpdateTransform",
                {"TransformName": "NeedleToStylus", "TransformValue": value, "Secret": SECRET},
            )
            assert ok, text
    finally:
        stack.close()  # every file is complete once the processes stopped
    written = [stack.tracker.log(), stack.registration.log()] if stack.tracker and stack.registration else []
    written += [
        p.read_text(errors="replace") for p in stack.sessions.rglob("*") if p.is_file() and p.suffix != ".npz"
    ]
    assert written and not any(SECRET in text for text in written), "the secret was written somewhere"


def test_a_report_string_is_not_an_input(stack: Stack) -> None:
    """STRING messages other than CMD_ are not inputs: a remote one changes nothing and is not refused."""
    with IgtlPeer(stack.registration_port, source=REMOTE) as remote:
        remote.send(Message("STRING", "Note", StringBody("hello")))
        ok, _, _, _ = remote.command("GetStatus")
        assert ok
