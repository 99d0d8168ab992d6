"""The sim profile of docker-compose.yml run as local processes (rewriting rule: conftest.py), then the
whole registration workflow through regctl, checked against the simulator's ground truth."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from navdemo import planning

from .conftest import FEMUR_PATH, ROOT, SIM_PROFILE_SERVICES, LocalCompose, Stack, load_compose_yaml

pytestmark = pytest.mark.timeout(120)

REPORT_CONTRACT_KEYS = {
    "landmark_registration",
    "surface_registration",
    "expected_tre_mm",
    "timing_ms",
    "warnings",
    "status",
}


class Control:
    """vicra-sim's JSON-lines control interface (contract "vicra-sim")."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.file = self.sock.makefile("rwb")

    def __call__(self, **request: Any) -> dict[str, Any]:
        self.file.write(json.dumps(request).encode() + b"\n")
        self.file.flush()
        reply = json.loads(self.file.readline())
        assert reply.get("ok") is True, f"{request} -> {reply}"
        return reply

    def close(self) -> None:
        self.file.close()
        self.sock.close()


@pytest.fixture(scope="module")
def running(
    tmp_path_factory: pytest.TempPathFactory, venv_bin_module: Path
) -> Iterator[tuple[Stack, dict[str, float]]]:
    """The three sim-profile services, started in compose's dependency order and healthy."""
    tmp = tmp_path_factory.mktemp("stack")
    local = LocalCompose(load_compose_yaml(), venv_bin_module, tmp / "volumes")
    (tmp / "logs").mkdir()
    stack = Stack(local, tmp / "logs")
    ready: dict[str, float] = {}
    try:
        for service in SIM_PROFILE_SERVICES:
            stack.start(service)
            ready[service] = stack.wait_healthy(service)
        yield stack, ready
    finally:
        codes = stack.stop()
        # services must stop on SIGTERM, not need SIGKILL
        for name, code in codes.items():
            assert code is not None and code != -9, f"{name} needed SIGKILL:\n{stack.log(name)}"


def regctl(stack: Stack, venv_bin: Path, command: str, *attributes: str, ok: bool = True) -> dict[str, Any]:
    port = stack.local.ports[("registration-service", 18945)]
    result = subprocess.run(
        [str(venv_bin / "regctl"), "--host", "127.0.0.1", "--port", str(port), "--json", command, *attributes],
        capture_output=True, text=True, timeout=30, cwd=ROOT,
    )  # fmt: skip
    assert (result.returncode == 0) == ok, (
        f"regctl {command} {attributes}: rc={result.returncode}\n{result.stdout}\n{result.stderr}"
    )
    reply = json.loads(result.stdout)
    assert isinstance(reply, dict)
    return reply


def _message(reply: dict[str, Any]) -> str:
    return str(reply.get("message", reply.get("Message", "")))


def collect(stack: Stack, venv_bin: Path, command: str, *attributes: str) -> dict[str, Any]:
    """A Collect* command; the service waits for a still window itself, so one retry at most."""
    attempts = 3
    for _ in range(attempts):
        port = stack.local.ports[("registration-service", 18945)]
        result = subprocess.run(
            [str(venv_bin / "regctl"), "--host", "127.0.0.1", "--port", str(port), "--json", command, *attributes],
            capture_output=True, text=True, timeout=30, cwd=ROOT,
        )  # fmt: skip
        if result.returncode == 0:
            return dict(json.loads(result.stdout))
        time.sleep(0.3)
    raise AssertionError(f"{command} {attributes} failed {attempts} times: {result.stdout} {result.stderr}")


def test_sim_profile_services_stay_up_and_become_healthy(running: tuple[Stack, dict[str, float]]) -> None:
    stack, ready = running
    time.sleep(1.0)
    for service in SIM_PROFILE_SERVICES:
        assert stack.procs[service].poll() is None, f"{service} exited:\n{stack.log(service)}"
        assert ready[service] < 30


def test_tracker_server_streams_the_configured_transforms(
    running: tuple[Stack, dict[str, float]], igtl_peers: Path
) -> None:
    """The reference C++ receiver reads TRANSFORMs from the compose tracker-server with valid CRCs."""
    stack, _ = running
    port = stack.local.ports[("tracker-server", 18944)]
    result = subprocess.run(
        [str(igtl_peers / "igtl_recv_count"), "127.0.0.1", str(port), "30", "--timeout-ms", "3000"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr
    for name in ("StylusToTracker", "ReferenceToTracker", "StylusToReference"):
        assert any("TRANSFORM" in line and name in line for line in result.stdout.splitlines()), name


def test_workflow_through_regctl_matches_ground_truth(
    running: tuple[Stack, dict[str, float]], venv_bin_module: Path, tmp_path: Path, igtl_peers: Path
) -> None:
    stack, _ = running
    bin_dir = venv_bin_module
    from registration_service.io.mesh import load_mesh

    mesh = load_mesh(FEMUR_PATH)
    surface = planning.prepare_surface(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    rng = np.random.default_rng(11)
    planned = planning.choose_landmarks(surface, 4, rng)
    # SetPlannedLandmarks reads only from its allowed folders (by default the session folder).
    plan = stack.local.volume_root / "sessions" / "plan.csv"
    plan.write_text(
        "label,x,y,z\n" + "".join(f"L{i + 1},{x},{y},{z}\n" for i, (x, y, z) in enumerate(planned))
    )
    control = Control(stack.local.ports[("vicra-sim", 8766)])
    try:
        regctl(stack, bin_dir, "SetModel", f"File={FEMUR_PATH}")
        regctl(stack, bin_dir, "SetPlannedLandmarks", f"File={plan}")
        # a failed command changes nothing and says why
        regctl(stack, bin_dir, "CollectLandmark", "Index=99", ok=False)
        for i, point in enumerate(planned, start=1):
            control(cmd="place_tip", point=planning.touched_point(surface, point, 1.0, rng).tolist())
            collect(stack, bin_dir, "CollectLandmark", f"Index={i}")
        regctl(stack, bin_dir, "RegisterLandmarks")
        points = planning.choose_surface_points(surface, 6, rng, avoid=planned)
        for point in points:
            control(cmd="place_tip", point=point.tolist())
            collect(stack, bin_dir, "CollectSurfacePoint")
        regctl(stack, bin_dir, "RegisterSurface")
        reply = regctl(stack, bin_dir, "GetReport")
        # the truth for the reference as the tracker sees it: its own systematic error cancels in navigation
        truth = np.asarray(control(cmd="ground_truth")["ReferenceToRasAsTracked"], dtype=float)
    finally:
        control.close()

    text = reply.get("report") or _message(reply)
    report = text if isinstance(text, dict) else json.loads(text)
    assert set(report) >= REPORT_CONTRACT_KEYS
    assert report["status"] == "ok", report.get("warnings")
    surface_block = report["surface_registration"]
    assert set(surface_block["surface_distance_mm"]) >= {"mean", "std", "rms", "max", "min"}
    assert len(surface_block["residuals_mm"]) == 6
    assert len(report["landmark_registration"]["residuals_mm"]) == 4
    matrix = np.asarray(surface_block["matrix"], dtype=float)
    targets = planning.held_out_targets(surface, np.r_[planned, points])
    tre = planning.error_summary(planning.target_errors(matrix, truth, targets))
    assert tre["mean"] < 1.0 and tre["max"] < 2.0, tre

    # ReferenceToRas reaches a reference OpenIGTLink client of the registration service
    port = stack.local.ports[("registration-service", 18945)]
    result = subprocess.run(
        [str(igtl_peers / "igtl_recv_count"), "127.0.0.1", str(port), "0", "--duration-s", "1.5"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    lines = [line for line in result.stdout.splitlines() if 'type=TRANSFORM device="ReferenceToRas"' in line]
    assert lines, result.stdout
    assert "crc=ok" in lines[-1], lines[-1]
    found = re.search(r"m34=(\S+)", lines[-1])
    assert found, lines[-1]
    numbers = [float(x) for x in found[1].split(",")]
    np.testing.assert_allclose(np.reshape(numbers, (3, 4)), matrix[:3], atol=1e-3)

    # the session directory on the compose volume
    sessions = stack.local.volume_root / "sessions"
    files = {p.suffix for p in sessions.rglob("*") if p.is_file()}
    assert {".json", ".csv", ".png"} <= files, sorted(p.name for p in sessions.rglob("*"))
