"""vicra-sim, tracker-server and registration-service as separate processes, driven through regctl.

The simulator touches known model points (place_tip); the final ReferenceToRas is compared with the
simulator's ground truth. Also: refusals while the stylus is hidden or moving, bad commands, a broken
model file, kill -9 during collection, pivot calibration, and ``regctl watch``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from navdemo.compose import free_local_port
from protocols.igtl.client import IgtlClient
from protocols.igtl.commands import build_command_message, parse_command_reply
from registration_service.config import BUNDLED_FEMUR
from registration_service.io.mesh import load_mesh
from registration_service.io.points import write_markups_json

from .conftest import spread_points

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(120)


class SimControl:
    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=5)
        self.file = self.sock.makefile("rwb")
        self.lock = threading.Lock()

    def request(self, **payload: Any) -> dict[str, Any]:
        with self.lock:
            self.file.write(json.dumps(payload).encode() + b"\n")
            self.file.flush()
            reply = json.loads(self.file.readline())
        assert reply["ok"], reply
        return dict(reply)

    def place_tip(self, point: np.ndarray) -> None:
        self.request(cmd="place_tip", point=[float(v) for v in point])

    def close(self) -> None:
        self.file.close()
        self.sock.close()


class Commander:
    """A persistent OpenIGTLink command connection (the way Slicer keeps one), on its own event loop."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.client: IgtlClient | None = None
        self.next_id = 0

    def connect(self, port: int) -> None:
        async def start() -> None:
            if self.client is not None:
                await self.client.close()
            self.client = IgtlClient("127.0.0.1", port, backoff_max=0.3)
            await self.client.start()
            await self.client.wait_connected(10)

        asyncio.run_coroutine_threadsafe(start(), self.loop).result(15)

    def command(self, name: str, legacy: bool, attributes: dict[str, str]) -> dict[str, Any]:
        self.next_id += 1
        msg = build_command_message(name, attributes, self.next_id, legacy=legacy)
        assert self.client is not None
        reply = asyncio.run_coroutine_threadsafe(self.client.request(msg, 20), self.loop).result(25)
        command_id, result = parse_command_reply(reply)
        assert command_id == self.next_id
        assert reply.device_name == (f"ACK_{command_id}" if legacy else "command")
        return {"ok": result.ok, "message": result.message, "metadata": dict(result.metadata)}

    def send_without_waiting(self, name: str, attributes: dict[str, str]) -> concurrent.futures.Future[Any]:
        self.next_id += 1
        msg = build_command_message(name, attributes, self.next_id)
        assert self.client is not None
        return asyncio.run_coroutine_threadsafe(self.client.request(msg, 20), self.loop)

    def close(self) -> None:
        async def stop() -> None:
            if self.client is not None:
                await self.client.close()

        asyncio.run_coroutine_threadsafe(stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


class Stack:
    def __init__(self, bin_dir: Path, folder: Path, config: str = "configs/registration.yaml") -> None:
        self.bin = bin_dir
        self.folder = folder
        self.config = config
        self.sessions = folder / "sessions"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.tracker_port = free_local_port()
        self.service_port = 0
        self.commander = Commander()

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = open(self.folder / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, cwd=ROOT, start_new_session=True)
        self.procs[name] = proc
        return proc

    def _line(self, proc: subprocess.Popen[bytes], what: str, timeout: float = 30.0) -> str:
        assert proc.stdout is not None
        result: list[str] = []
        reader = threading.Thread(target=lambda: result.append(proc.stdout.readline().decode()), daemon=True)  # type: ignore[union-attr]
        reader.start()
        reader.join(timeout)
        assert result and result[0], f"{what}: no output line (exit {proc.poll()})"
        return result[0].strip()

    def start(self, transport: str = "pty") -> None:
        """vicra-sim on a pty (as a serial adapter) or, with ``transport="tcp"``, on TCP (as a Vega; no pty to
        share with other programs on the machine), then tracker-server and registration-service."""
        where = ["--pty"] if transport == "pty" else ["--tcp", "127.0.0.1:0"]
        sim = self._spawn(
            "vicra-sim", [str(self.bin / "vicra-sim"), *where, "--control", "127.0.0.1:0", "--seed", "4"]
        )
        link = self._line(sim, "vicra-sim link")
        control = self._line(sim, "vicra-sim control").split()[-1]
        host, _, port = control.rpartition(":")
        self.sim = SimControl(host, int(port))
        device = f"serial://{link}" if transport == "pty" else f"socket://{link}"
        self._spawn(
            "tracker-server",
            [
                str(self.bin / "tracker-server"),
                "--config",
                "configs/sim.yaml",
                "--device",
                device,
                "--port",
                str(self.tracker_port),
            ],
        )
        self.start_service()

    def start_service(self) -> None:
        self.service_port = free_local_port()
        proc = self._spawn(
            "registration-service",
            [
                str(self.bin / "registration-service"),
                "--config",
                self.config,
                "--tracker",
                f"127.0.0.1:{self.tracker_port}",
                "--port",
                str(self.service_port),
                "--session-dir",
                str(self.sessions),
                "--panel",
                "127.0.0.1:0",
                # The tests write their model and plan files here.
                "--file-dir",
                str(self.folder),
            ],
        )
        line = self._line(proc, "registration-service")
        assert "listening" in line, line
        self.commander.connect(self.service_port)
        deadline = time.monotonic() + 20
        while self.call("GetStatus")["metadata"].get("PointerValid") != "1":
            assert time.monotonic() < deadline, "the stylus never became valid"
            time.sleep(0.2)

    def kill_service(self) -> None:
        proc = self.procs.pop("registration-service")
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def regctl(
        self, command: str, *, legacy: bool = False, **attributes: object
    ) -> tuple[int, dict[str, Any]]:
        argv = [str(self.bin / "regctl"), "--port", str(self.service_port), "--json", "--timeout", "20"]
        if legacy:
            argv.append("--legacy")
        argv += [command, *(f"{k}={v}" for k, v in attributes.items())]
        done = subprocess.run(argv, capture_output=True, timeout=40, check=False)
        text = done.stdout.decode().strip()
        return done.returncode, json.loads(text) if text else {}

    def call(self, command: str, *, legacy: bool = False, **attributes: object) -> dict[str, Any]:
        return self.commander.command(command, legacy, {k: str(v) for k, v in attributes.items()})

    def ok(self, command: str, *, regctl: bool = False, **kwargs: Any) -> dict[str, Any]:
        if regctl:
            code, reply = self.regctl(command, **kwargs)
            assert code == 0, (command, reply)
        else:
            reply = self.call(command, **kwargs)
        assert reply["ok"], (command, reply)
        return reply

    def fail(self, command: str, reason: str, *, regctl: bool = False, **kwargs: Any) -> dict[str, Any]:
        if regctl:
            code, reply = self.regctl(command, **kwargs)
            assert code == 1, (command, reply)
        else:
            reply = self.call(command, **kwargs)
        assert not reply["ok"], (command, reply)
        assert reason in reply["message"], (command, reply["message"])
        return reply

    def stop(self) -> None:
        self.commander.close()
        self.sim.close()
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


@pytest.fixture(scope="module")
def stack(venv_bin: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = Stack(venv_bin, tmp_path_factory.mktemp("stack"))
    try:
        s.start()
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def femur() -> tuple[np.ndarray, Path]:
    return np.asarray(load_mesh(BUNDLED_FEMUR).vertices), BUNDLED_FEMUR


def plan(stack: Stack, vertices: np.ndarray, count: int = 4) -> np.ndarray:
    planned = spread_points(vertices, count)
    path = stack.folder / "plan.mrk.json"
    write_markups_json(path, [f"L-{i + 1}" for i in range(count)], planned, name="PlannedLandmarks")
    stack.ok("SetPlannedLandmarks", File=path)
    return planned


def status(stack: Stack) -> dict[str, str]:
    return dict(stack.ok("GetStatus")["metadata"])


def test_workflow_matches_ground_truth(stack: Stack, femur: tuple[np.ndarray, Path]) -> None:
    vertices, model_file = femur
    stack.ok("Reset")
    stack.ok("SetModel", regctl=True, legacy=True, File=model_file)
    planned = plan(stack, vertices)
    stack.fail("RegisterLandmarks", "at least 3")
    for i, point in enumerate(planned, start=1):
        stack.sim.place_tip(point)
        reply = stack.ok("CollectLandmark", regctl=i == 1, legacy=i % 2 == 0, Index=i)
        assert reply["message"].startswith(f"landmark {i}")
    landmarks = stack.ok("RegisterLandmarks")
    assert float(landmarks["metadata"]["FRE"]) < 1.0
    for point in spread_points(vertices, 22, first=9)[4:12]:
        stack.sim.place_tip(point)
        stack.ok("CollectSurfacePoint")
    surface = stack.ok("RegisterSurface", MaxIterations=60)
    assert "surface distance" in surface["message"]

    report = stack.ok("GetReport", regctl=True, legacy=True)
    data = json.loads(report["message"])
    assert data["status"] == "ok"
    matrix = np.asarray(data["surface_registration"]["matrix"])
    # the truth as the tracker sees the reference (its systematic error cancels in navigation)
    truth = np.asarray(stack.sim.request(cmd="ground_truth")["ReferenceToRasAsTracked"])
    homogeneous = np.c_[vertices, np.ones(len(vertices))]
    errors = np.linalg.norm((matrix @ np.linalg.inv(truth) @ homogeneous.T).T[:, :3] - vertices, axis=1)
    # vicra-sim now errs like a Vicra (0.25 mm RMS volumetric field, stylus tip 0.3 mm off nominal): the true
    # error over the bone is about 0.55 mm; the bound is navdemo's 1 mm target.
    assert errors.mean() < 1.0, errors.mean()

    folder = Path(status(stack)["SessionDir"])
    for name in (
        "journal.jsonl",
        "registration-report.json",
        "registration-errors.csv",
        "ReferenceToRas.h5",
        "CollectedLandmarks.mrk.json",
        "SurfacePoints.mrk.json",
        "residuals.png",
    ):
        assert (folder / name).is_file(), name
    assert (folder / "residuals.png").read_bytes().startswith(b"\x89PNG")


def test_refusals_change_nothing(stack: Stack, femur: tuple[np.ndarray, Path]) -> None:
    vertices, _ = femur
    stack.ok("Reset")
    planned = plan(stack, vertices)
    stack.sim.place_tip(planned[0])
    stack.ok("CollectLandmark", Index=1)
    before = status(stack)

    stack.sim.request(cmd="hide", tool="Stylus")
    time.sleep(0.6)
    stack.fail("CollectLandmark", "StylusToReference", Index=2)
    stack.fail("CollectSurfacePoint", "StylusToReference", legacy=True)
    stack.sim.request(cmd="show", tool="Stylus")
    time.sleep(0.2)

    moving = threading.Event()

    def wiggle() -> None:
        k = 0
        while not moving.is_set():
            stack.sim.place_tip(planned[1] if k % 2 else planned[2])
            k += 1
            time.sleep(0.04)

    mover = threading.Thread(target=wiggle, daemon=True)
    mover.start()
    try:
        stack.fail("CollectLandmark", "stylus moving", Index=2)
    finally:
        moving.set()
        mover.join(5)

    stack.fail("Collect", "Unknown command")
    stack.fail("Collect", "Unknown command", regctl=True, legacy=True)
    stack.fail("CollectLandmark", "Index is required", regctl=True)
    stack.fail("CollectLandmark", "must be an integer", legacy=True, Index="two")
    stack.fail("DeletePoint", "Group must be one of", Group="Bones", Index=1)
    stack.fail("RegisterLandmarks", "at least 3")
    broken = stack.folder / "broken.ply"
    broken.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    stack.fail("SetModel", "broken.ply", File=broken)
    after = status(stack)
    for key in ("Landmarks", "LandmarkIndices", "SurfacePoints", "Model", "Step", "Session"):
        assert after[key] == before[key], key
    stack.fail("GetStatus", "unknown attribute", legacy=True, Bogus="1")


def test_kill_9_during_collection_loses_nothing_acknowledged(
    stack: Stack, femur: tuple[np.ndarray, Path]
) -> None:
    vertices, _ = femur
    stack.ok("Reset")
    planned = plan(stack, vertices)
    acknowledged = []
    for i, point in enumerate(planned[:3], start=1):
        stack.sim.place_tip(point)
        acknowledged.append(stack.ok("CollectLandmark", Index=i)["metadata"]["Position"])
    session = status(stack)["Session"]
    stack.sim.place_tip(planned[3])
    in_flight = stack.commander.send_without_waiting("CollectLandmark", {"Index": "4"})
    time.sleep(0.2)  # the service is now waiting for the still window of landmark 4
    assert not in_flight.done()
    stack.kill_service()
    with pytest.raises(Exception):  # noqa: B017 - the connection is lost without a reply
        in_flight.result(10)
    stack.start_service()
    after = status(stack)
    assert after["Session"] == session
    report = json.loads(stack.ok("GetReport")["message"])
    positions = [" ".join(f"{v:.4f}" for v in p["position"]) for p in report["points"]["landmarks"]][:3]
    assert positions == acknowledged
    assert after["LandmarkIndices"] in ("1 2 3", "1 2 3 4")  # an unacknowledged point may or may not be there
    stack.sim.place_tip(planned[3])
    stack.ok("CollectLandmark", Index=4)
    assert float(stack.ok("RegisterLandmarks")["metadata"]["FRE"]) < 1.0


def test_pivot_calibration_recovers_the_simulator_tip(stack: Stack) -> None:
    stack.sim.request(cmd="pivot", center=[0.0, 0.0, 0.0], angle_deg=25.0, period_s=2.0)
    time.sleep(0.3)
    stack.ok("StartPivotCalibration")
    time.sleep(2.5)
    reply = stack.ok("StopPivotCalibration")
    tip = np.fromstring(reply["metadata"]["StylusTipToStylus"], sep=" ").reshape(4, 4)[:3, 3]
    truth = np.asarray(stack.sim.request(cmd="ground_truth")["StylusTipToStylus"])[:3, 3]
    assert np.linalg.norm(tip - truth) < 1.0, (tip, truth)
    stack.sim.place_tip(np.asarray(load_mesh(BUNDLED_FEMUR).vertices)[0])


def test_regctl_watch_shows_tools_and_outputs(stack: Stack) -> None:
    done = subprocess.run(
        [
            str(stack.bin / "regctl"),
            "--port",
            str(stack.service_port),
            "--tracker",
            f"127.0.0.1:{stack.tracker_port}",
            "watch",
            "--duration",
            "1.2",
        ],
        capture_output=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    last = done.stdout.decode().strip().splitlines()[-1]
    assert "StylusToReference=OK" in last and "landmarks" in last


def test_tip_transform_as_pointer_needs_no_tip_offset(stack: Stack, femur: tuple[np.ndarray, Path]) -> None:
    vertices, _ = femur
    stack.ok("Reset")
    planned = plan(stack, vertices)
    stack.sim.place_tip(planned[0])
    marker = np.fromstring(stack.ok("CollectLandmark", Index=1)["metadata"]["Position"], sep=" ")
    stack.ok("SelectTools", Pointer="StylusTipToReference")
    try:
        stack.fail("StartPivotCalibration", "already the tip")
        tip = np.fromstring(stack.ok("CollectLandmark", Index=1)["metadata"]["Position"], sep=" ")
    finally:
        stack.ok("SelectTools", Pointer="StylusToReference")
    assert np.linalg.norm(tip - marker) < 1.0, (tip, marker)


def test_verification_on_the_real_stack(stack: Stack, femur: tuple[np.ndarray, Path]) -> None:
    """After a registration: StylusTipToRas streams with SurfaceDistanceMm; VerifyPoint on the bone reads near 0;
    a checkpoint touched again reads near 0 until vicra-sim bumps the reference on the bone, which it catches."""
    vertices, model_file = femur
    stack.ok("Reset")
    stack.ok("SetModel", File=model_file)
    planned = plan(stack, vertices)
    for i, point in enumerate(planned, start=1):
        stack.sim.place_tip(point)
        stack.ok("CollectLandmark", Index=i)
    stack.ok("RegisterLandmarks")
    for point in spread_points(vertices, 22, first=9)[4:14]:
        stack.sim.place_tip(point)
        stack.ok("CollectSurfacePoint")
    stack.ok("RegisterSurface")

    live: list[Any] = []
    loop = stack.commander.loop

    async def listen() -> IgtlClient:
        client = IgtlClient(
            "127.0.0.1",
            stack.service_port,
            on_message=lambda m: live.append(m) if m.device_name == "StylusTipToRas" else None,
        )
        await client.start()
        await client.wait_connected(10)
        return client

    client = asyncio.run_coroutine_threadsafe(listen(), loop).result(15)
    try:
        touched = vertices[700]
        stack.sim.place_tip(touched)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and len(live) < 5:
            time.sleep(0.05)
        assert len(live) >= 5, "no StylusTipToRas"
        last = live[-1]
        assert abs(float(last.metadata["SurfaceDistanceMm"])) < 1.5
        assert np.linalg.norm(np.asarray(last.body.matrix)[:3, 3] - touched) < 2.0
    finally:
        asyncio.run_coroutine_threadsafe(client.close(), loop).result(10)

    stack.sim.place_tip(planned[1])
    on_bone = stack.ok("VerifyPoint", Label="L-2")
    assert abs(float(on_bone["metadata"]["SurfaceDistanceMm"])) < 1.5
    assert float(on_bone["metadata"]["LandmarkDistanceMm"]) < 2.0
    divot = vertices[1100]
    stack.sim.place_tip(divot)
    stack.ok("SetCheckpoint", Label="Divot")
    again = stack.ok("VerifyCheckpoint", Label="Divot")
    assert again["metadata"]["Moved"] == "0", again["message"]
    stack.sim.request(cmd="bump_reference", translation_mm=[0.0, 2.5, 0.0], rotation_deg=1.0)
    stack.sim.place_tip(divot)  # the bone did not move: the same bone point, now off in the reference frame
    time.sleep(0.3)
    bumped = stack.ok("VerifyCheckpoint", Label="Divot")
    assert bumped["metadata"]["Moved"] == "1", bumped["message"]
    assert "the reference may have moved: re-register" in bumped["message"]
    assert "the reference may have moved" in status(stack)["VerificationWarnings"]
