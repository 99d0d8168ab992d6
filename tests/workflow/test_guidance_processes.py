"""Guided and live registration against the real processes: vicra-sim, tracker-server and registration-service, each
its own process; commands over OpenIGTLink, outputs read by OpenIGTLink clients (ours at header v2 for the metadata,
the reference C++ library's for the bytes)."""

from __future__ import annotations

import asyncio
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from protocols.igtl.client import IgtlClient
from protocols.igtl.codec import Message
from registration_service.config import BUNDLED_FEMUR
from registration_service.io.mesh import load_mesh
from registration_service.io.points import write_markups_json
from vicra_sim.model import closest_points_on_triangles

from .conftest import spread_points
from .test_processes import ROOT, Stack

pytestmark = pytest.mark.timeout(180)
GOAL_MM = 0.35  # registration.target_tre_mm in this module's config: not reached over the whole bone here


class Listener:
    """An OpenIGTLink client of registration-service that keeps every TRANSFORM ReferenceToRas and POINT
    SuggestedPoints it receives, with its arrival time."""

    def __init__(self, port: int) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.lock = threading.Lock()
        self.messages: list[tuple[float, Message]] = []

        def keep(msg: Message) -> None:
            if msg.device_name in ("ReferenceToRas", "SuggestedPoints"):
                with self.lock:
                    self.messages.append((time.monotonic(), msg))

        async def start() -> IgtlClient:
            client = IgtlClient("127.0.0.1", port, on_message=keep, backoff_max=0.3)
            await client.start()
            await client.wait_connected(10)
            return client

        self.client = asyncio.run_coroutine_threadsafe(start(), self.loop).result(15)

    def since(self, mark: float, device: str) -> list[Message]:
        with self.lock:
            return [m for t, m in self.messages if t >= mark and m.device_name == device]

    def close(self) -> None:
        asyncio.run_coroutine_threadsafe(self.client.close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


class Bone:
    """The bundled femur as the simulator holds it: vertices, faces, normals, closest points."""

    def __init__(self) -> None:
        mesh = load_mesh(BUNDLED_FEMUR)
        self.vertices = np.asarray(mesh.vertices, dtype=float)
        self.triangles = np.asarray(mesh.triangles)
        corners = self.vertices[self.triangles]
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(normals, self.triangles[:, k], cross)
        self.normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)

    def closest(self, point: np.ndarray) -> np.ndarray:
        candidates = closest_points_on_triangles(point, self.vertices[self.triangles])
        return np.asarray(candidates[np.argmin(np.linalg.norm(candidates - point, axis=1))])

    def distance(self, point: np.ndarray) -> float:
        return float(np.linalg.norm(self.closest(point) - point))

    def normal_at(self, point: np.ndarray) -> np.ndarray:
        return np.asarray(self.normals[np.argmin(np.linalg.norm(self.vertices - point, axis=1))])

    def missed(self, point: np.ndarray, miss_mm: float, rng: np.random.Generator) -> np.ndarray:
        """Where a touch aimed at ``point`` lands: ``miss_mm`` RMS along the bone."""
        normal = self.normal_at(point)
        offset = rng.normal(scale=miss_mm / np.sqrt(2), size=3)
        offset -= normal * (offset @ normal)
        return self.closest(point + offset)


def point_of(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


@pytest.fixture(scope="module")
def stack(venv_bin: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    folder = tmp_path_factory.mktemp("guided")
    config = yaml.safe_load((ROOT / "configs" / "registration.yaml").read_text())
    config["registration"].update({"target_tre_mm": GOAL_MM, "stop_sampling_at_target": True})
    config["session_dir"] = str(folder / "sessions")
    path = folder / "registration.yaml"
    path.write_text(yaml.safe_dump(config))
    s = Stack(venv_bin, folder, str(path))
    try:
        s.start(transport="tcp")
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def bone() -> Bone:
    return Bone()


@pytest.fixture(scope="module")
def listener(stack: Stack) -> Iterator[Listener]:
    client = Listener(stack.service_port)
    yield client
    client.close()


def status(stack: Stack) -> dict[str, str]:
    return dict(stack.ok("GetStatus")["metadata"])


def settled(stack: Stack) -> dict[str, str]:
    """GetStatus once the guidance has been recomputed for the current state."""
    deadline = time.monotonic() + 10
    while (shown := status(stack)).get("GuidanceCurrent") != "1":
        assert time.monotonic() < deadline, shown
        time.sleep(0.05)
    return shown


def register_landmarks(stack: Stack, bone: Bone) -> np.ndarray:
    stack.ok("Reset")
    planned = spread_points(bone.vertices, 4)
    path = stack.folder / "plan.mrk.json"
    write_markups_json(path, [f"L-{i + 1}" for i in range(4)], planned, name="PlannedLandmarks")
    stack.ok("SetPlannedLandmarks", File=path)
    for i, point in enumerate(planned, start=1):
        stack.sim.place_tip(point)
        stack.ok("CollectLandmark", Index=i)
    stack.ok("RegisterLandmarks")
    return planned


def test_guidance_suggests_inside_the_region_and_the_expected_tre_falls(
    stack: Stack, bone: Bone, listener: Listener
) -> None:
    stack.ok("Reset")
    stack.fail("SuggestPoint", "RegisterLandmarks")  # no landmark registration yet: a FAIL naming the step
    register_landmarks(stack, bone)
    centre = bone.vertices[700]
    stack.ok("SetExposedRegion", CenterRas=" ".join(f"{v:.3f}" for v in centre), RadiusMm=30)
    rng = np.random.default_rng(5)
    history = []
    for step in range(6):
        reply = stack.ok("SuggestPoint", Count=3)
        meta = reply["metadata"]
        points = [point_of(meta[f"Point{k}"]) for k in (1, 2, 3)]
        after = [float(meta[f"ExpectedTREAfter{k}"]) for k in (1, 2, 3)]
        now = float(meta["ExpectedTRE"])
        assert after == sorted(after), meta  # best first
        assert after[0] < now
        for p in points:
            assert np.linalg.norm(p - centre) <= 30.0 + 1e-3  # inside the exposed region ...
            assert bone.distance(p) < 0.05  # ... on the bone
        history.append(now)
        touched = bone.missed(points[0], 2.0, rng)  # the surgeon aims at the first and misses a little
        stack.sim.place_tip(touched)
        stack.ok("CollectSurfacePoint")
        if step == 0:  # recomputed after the point, by itself
            assert settled(stack)["Point1"] != meta["Point1"]
    history.append(float(stack.ok("SuggestPoint")["metadata"]["ExpectedTRE"]))
    assert all(b < a + 1e-4 for a, b in zip(history, history[1:], strict=False)), history
    assert history[-1] < 0.8 * history[0], history

    shown = settled(stack)
    assert float(shown["ExpectedTRE"]) == pytest.approx(history[-1], abs=1e-3)
    mark = time.monotonic() - 1.0
    deadline = time.monotonic() + 5
    while not listener.since(mark, "SuggestedPoints"):
        assert time.monotonic() < deadline, "no POINT SuggestedPoints"
        time.sleep(0.05)
    message = listener.since(mark, "SuggestedPoints")[-1]
    assert [p.name for p in message.body.points][:1] == ["Next-1"]  # type: ignore[attr-defined]
    np.testing.assert_allclose(message.body.points[0].position, point_of(shown["Point1"]), atol=1e-3)  # type: ignore[attr-defined]
    assert message.metadata["Frame"] == "RAS"

    # a region from a model-space markups file: the surface within RadiusMm of any of its points
    outline = bone.vertices[[300, 320]]
    path = stack.folder / "exposure.mrk.json"
    write_markups_json(path, ["E-1", "E-2"], outline, name="Exposure")
    stack.ok("SetExposedRegion", File=path, RadiusMm=12)
    meta = stack.ok("SuggestPoint", Count=2)["metadata"]
    for k in (1, 2):
        p = point_of(meta[f"Point{k}"])
        assert np.min(np.linalg.norm(outline - p, axis=1)) <= 12.0 + 1e-3

    # targets: model-space points the expected TRE is taken over
    targets = stack.folder / "targets.mrk.json"
    write_markups_json(targets, ["T-1", "T-2", "T-3"], bone.vertices[[300, 310, 320]], name="Targets")
    stack.ok("SetTargets", File=targets)
    meta = stack.ok("SuggestPoint")["metadata"]
    assert "3 targets" in meta["Targets"]
    assert float(meta["ExpectedTRE"]) < history[-1]  # three points near the exposure, not the whole bone
    stack.ok("SetTargets", Clear=1)


def test_bad_guidance_inputs_fail_and_change_nothing(stack: Stack, bone: Bone, tmp_path: Path) -> None:
    register_landmarks(stack, bone)
    stack.ok("SetExposedRegion", CenterRas=" ".join(f"{v:.3f}" for v in bone.vertices[900]), RadiusMm=25)
    before = settled(stack)
    far = bone.vertices.mean(axis=0) + np.array([0.0, 0.0, 400.0])
    points = stack.folder / "far.mrk.json"  # the service may read files only from its --file-dir folders
    write_markups_json(points, ["F-1"], far[None], name="Far")
    outside = tmp_path / "exposure.mrk.json"
    write_markups_json(outside, ["E-1"], bone.vertices[[900]], name="Exposure")
    for attributes, reason in (
        ({"CenterRas": " ".join(f"{v:.1f}" for v in far), "RadiusMm": "50"}, "does not reach the model"),
        ({"CenterRas": " ".join(f"{v:.3f}" for v in bone.vertices[5]), "RadiusMm": "0.4"}, "empty"),
        ({"File": str(points), "RadiusMm": "10"}, "does not reach the model"),
        ({"CenterRas": "1 2", "RadiusMm": "10"}, "CenterRas must be three"),
        ({"CenterRas": "1 2 3"}, "RadiusMm is required"),
        ({"CenterRas": "1 2 3", "RadiusMm": "-4"}, "RadiusMm must be in"),
        ({"CenterRas": "1 2 3", "RadiusMm": "10", "File": str(points)}, "give CenterRas"),
        ({}, "give CenterRas"),
        ({"File": str(stack.folder / "missing.mrk.json")}, "not found"),
        ({"File": str(outside)}, "not in a folder this service may read"),
        ({"Radius": "3"}, "unknown attribute"),
    ):
        stack.fail("SetExposedRegion", reason, **attributes)
    stack.fail("SuggestPoint", "Count must be", Count=0)
    stack.fail("SuggestPoint", "must be an integer", Count="two")
    stack.fail("SuggestPoint", "Count must be in", Count=500)
    stack.fail("SetTargets", "not found", File=str(stack.folder / "missing.mrk.json"))
    stack.fail("SetTargets", "not in a folder this service may read", File=str(outside))
    stack.fail("SetTargets", "give File")
    stack.fail("SetTargets", "lies", File=str(points))  # 400 mm off the bone: another space?
    after = settled(stack)
    for key in ("Region", "Step", "Session", "Landmarks", "SurfacePoints", "Point1", "ExpectedTRE"):
        assert after.get(key) == before.get(key), key
    # suggestions from the region set before the refusals
    meta = stack.ok("SuggestPoint")["metadata"]
    assert np.linalg.norm(point_of(meta["Point1"]) - bone.vertices[900]) <= 25.0 + 1e-3


def paint(stack: Stack, path: list[np.ndarray] | np.ndarray, period_s: float, lift_mm: float = 0.0) -> None:
    """Touch each point in turn; with ``lift_mm`` the tip hovers that far above it (the stylus drawn back along its
    own axis, which vicra-sim holds close to the bone's normal)."""
    for point in path:
        pose = np.asarray(
            stack.sim.request(cmd="place_tip", point=[float(v) for v in point])["StylusToTracker"]
        )
        if lift_mm:
            pose[:3, 3] += lift_mm * pose[:3, 2]  # the tip is at -160 mm along the stylus's z axis
            stack.sim.request(cmd="move_tool", tool="Stylus", matrix=pose.tolist())
        time.sleep(period_s)


def test_live_registration_while_sampling(stack: Stack, bone: Bone, listener: Listener) -> None:
    register_landmarks(stack, bone)
    stack.ok("SetTargets", Clear=1)
    stack.ok("SetExposedRegion", Clear=1)
    rng = np.random.default_rng(2)
    patch = spread_points(
        bone.vertices[np.linalg.norm(bone.vertices - bone.vertices[700], axis=1) < 40], 30, first=0
    )

    # points lifted 6 mm off the bone: every live fit of them fails the quality gates and is never sent
    mark = time.monotonic()
    stack.ok("StartSurfaceSampling", MinDistanceMm=3)
    paint(stack, patch[:5], 0.25, lift_mm=6.0)
    time.sleep(0.5)
    shown = status(stack)
    assert int(shown["SurfacePoints"]) >= 4
    assert int(shown["LiveWithheld"]) >= 1, shown
    assert shown["LiveWithheldReason"]
    assert not [m for m in listener.since(mark, "ReferenceToRas") if m.metadata.get("Live") == "1"]
    stack.ok("StopSurfaceSampling")
    stack.ok("ClearPoints", Group="Surface")
    stack.sim.place_tip(patch[5])  # back on the bone before sampling starts again

    mark = time.monotonic()
    stack.ok("StartSurfaceSampling", MinDistanceMm=3)
    paint(stack, [bone.missed(p, 0.5, rng) for p in patch[5:20]], 0.2)
    time.sleep(0.5)
    painted = time.monotonic()
    stop = stack.ok("StopSurfaceSampling")
    # the live fits come first, yet with the stylus pausing between points the guidance follows them while sampling
    with listener.lock:
        suggested = [
            m for t, m in listener.messages if mark <= t <= painted and m.device_name == "SuggestedPoints"
        ]
    # a new guidance has a new expected TRE (the outputs also republish one unchanged)
    updates = {m.metadata["ExpectedTRE"] for m in suggested}
    assert len(updates) >= 3, [m.metadata for m in suggested]
    assert "live registrations" in stop["message"]
    live = [m for m in listener.since(mark, "ReferenceToRas") if m.metadata.get("Live") == "1"]
    counts = [int(m.metadata["PointCount"]) for m in live]
    assert len(set(counts)) >= 3, counts  # republished as points arrive
    assert counts == sorted(counts)
    assert all(m.metadata["TransformValid"] == "1" for m in live)
    assert all(float(m.metadata["ExpectedTRE"]) > 0 for m in live)
    assert [float(m.metadata["ExpectedTRE"]) for m in live][-1] < float(live[0].metadata["ExpectedTRE"])
    assert status(stack)["Live"] == "1"

    mark = time.monotonic()
    stack.ok("RegisterSurface")
    deadline = time.monotonic() + 5
    while not [m for m in listener.since(mark, "ReferenceToRas") if m.metadata.get("Live") == "0"]:
        assert time.monotonic() < deadline, "no registration of record (Live=0) after RegisterSurface"
        time.sleep(0.05)
    record = [m for m in listener.since(mark, "ReferenceToRas") if m.metadata.get("Live") == "0"][-1]
    assert record.metadata["RegistrationStep"] == "surface"
    # the fit of record starts again from the landmarks and is robust over all points; the last live fit may
    # lack the newest point: the two agree well inside the expected TRE over the bone
    difference = np.asarray(record.body.matrix) @ np.linalg.inv(np.asarray(live[-1].body.matrix))  # type: ignore[attr-defined]
    moved = np.linalg.norm(
        (difference[:3, :3] @ bone.vertices.T).T + difference[:3, 3] - bone.vertices, axis=1
    )
    assert moved.max() < 0.5 * float(live[-1].metadata["ExpectedTRE"]) + 0.1, (moved.max(), live[-1].metadata)
    assert status(stack)["Live"] == "0"


def test_sampling_stops_by_itself_at_the_goal(stack: Stack, bone: Bone) -> None:
    register_landmarks(stack, bone)
    targets = stack.folder / "near.mrk.json"
    write_markups_json(targets, ["T-1", "T-2"], bone.vertices[[700, 705]], name="Targets")
    stack.ok("SetTargets", File=targets)
    rng = np.random.default_rng(3)
    patch = spread_points(
        bone.vertices[np.linalg.norm(bone.vertices - bone.vertices[700], axis=1) < 40], 30, first=0
    )
    stack.ok("StartSurfaceSampling", MinDistanceMm=3)
    for point in patch:
        stack.sim.place_tip(bone.missed(point, 0.5, rng))
        time.sleep(0.2)
        if status(stack)["SurfaceSampling"] == "0":
            break
    shown = settled(stack)  # TargetReached is the guidance's: recomputed (off the loop) once sampling stopped
    assert shown["SurfaceSampling"] == "0", "sampling did not stop at the goal"
    assert shown["SamplingStoppedAtTarget"] == "1"
    assert shown["TargetReached"] == "1"
    assert float(shown["LiveExpectedTRE"]) <= GOAL_MM
    assert "goal" in stack.ok("StopSurfaceSampling")["message"]
    stack.ok("SetTargets", Clear=1)


def test_the_reference_library_reads_the_suggested_points(stack: Stack, bone: Bone, igtl_peers: Path) -> None:
    register_landmarks(stack, bone)
    time.sleep(0.5)
    done = subprocess.run(
        [
            str(igtl_peers / "igtl_recv_count"),
            "127.0.0.1",
            str(stack.service_port),
            "0",
            "--duration-s",
            "1.5",
        ],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    lines = [line for line in done.stdout.splitlines() if "SuggestedPoints" in line]
    assert lines and all("POINT" in line for line in lines), done.stdout
