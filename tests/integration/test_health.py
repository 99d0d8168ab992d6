"""Health that means healthy, and resume without holes, with the real programs as separate processes.

tracker-server is healthy only while its device link is up and frames arrive; registration-service only
while it is subscribed to tracker-server and holds its configured model and plan. Both are asked through
their own ``health`` subcommand (a GetStatus exchange), exactly as the compose health checks ask them.
A configured model that cannot be loaded stops registration-service with the reason; a session resumed
after such a stop, or after a crash, has its model and plan.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml

from navdemo.compose import free_local_port
from registration_service.config import BUNDLED_FEMUR

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(180)
DEADLINE_S = 30.0  # generous: a loaded two-core machine; compose tests measure the real timing


class Processes:
    """Programs started in their own process groups, logs in a folder, all killed at the end."""

    def __init__(self, bin_dir: Path, folder: Path) -> None:
        self.bin = bin_dir
        self.folder = folder
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, program: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.folder / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(
            [str(self.bin / program), *args],
            stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, cwd=ROOT, start_new_session=True,
        )  # fmt: skip
        self.procs[name] = proc
        return proc

    def first_line(self, name: str, timeout_s: float = DEADLINE_S) -> str:
        proc = self.procs[name]
        assert proc.stdout is not None
        lines: list[bytes] = []
        reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()), daemon=True)  # type: ignore[union-attr]
        reader.start()
        reader.join(timeout_s)
        assert lines and lines[0], f"{name}: no output line (exit {proc.poll()}):\n{self.log(name)}"
        return lines[0].decode().strip()

    def log(self, name: str) -> str:
        path = self.folder / f"{name}.log"
        return path.read_text(errors="replace")[-4000:] if path.exists() else ""

    def kill(self, name: str) -> None:
        proc = self.procs.pop(name)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def stop_all(self) -> None:
        for name in list(self.procs):
            proc = self.procs[name]
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.kill(name)


@pytest.fixture
def procs(venv_bin: Path, tmp_path: Path) -> Iterator[Processes]:
    p = Processes(venv_bin, tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


def health(bin_dir: Path, program: str, port: int) -> tuple[int, str]:
    done = subprocess.run(
        [str(bin_dir / program), "health", "--port", str(port), "--timeout", "3"],
        capture_output=True, text=True, timeout=30, check=False,
    )  # fmt: skip
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, f"health must print one line, got {done.stdout!r} {done.stderr!r}"
    return done.returncode, lines[0]


def wait_for(check: Callable[[], tuple[int, str]], code: int, what: str) -> str:
    deadline = time.monotonic() + DEADLINE_S
    while True:
        got, line = check()
        if got == code:
            return line
        assert time.monotonic() < deadline, f"{what}: still exit {got} ({line}) after {DEADLINE_S} s"
        time.sleep(0.3)


def start_simulator(procs: Processes, port: int, *extra: str) -> int:
    """vicra-sim over TCP on ``port``; returns its control port."""
    procs.start("vicra-sim", "vicra-sim", "--tcp", f"127.0.0.1:{port}", "--control", "127.0.0.1:0", *extra)
    procs.first_line("vicra-sim")
    return int(procs.first_line("vicra-sim").rsplit(":", 1)[1])


def start_tracker(procs: Processes, device: str, port: int) -> None:
    procs.start(
        "tracker-server",
        "tracker-server",
        "--config",
        "configs/sim.yaml",
        "--device",
        device,
        "--port",
        str(port),
    )


def test_tracker_health_follows_the_device_link(procs: Processes, venv_bin: Path) -> None:
    sim_port, port = free_local_port(), free_local_port()
    start_simulator(procs, sim_port)
    start_tracker(procs, f"socket://127.0.0.1:{sim_port}", port)
    tracker_pid = procs.procs["tracker-server"].pid
    check = lambda: health(venv_bin, "tracker-server", port)  # noqa: E731
    line = wait_for(check, 0, "tracker-server healthy on the simulator")
    assert line.startswith("healthy: tracking on socket://") and "last frame" in line, line

    procs.kill("vicra-sim")  # the device goes away
    line = wait_for(check, 1, "tracker-server unhealthy without its device")
    assert line.startswith("unhealthy: ") and "device link" in line, line

    start_simulator(procs, sim_port)  # and comes back: the same tracker-server recovers
    line = wait_for(check, 0, "tracker-server healthy again")
    assert procs.procs["tracker-server"].pid == tracker_pid and procs.procs["tracker-server"].poll() is None


def test_tracker_health_with_a_stalled_device(procs: Processes, venv_bin: Path) -> None:
    """A device that stops answering (link open, no frames) is not healthy."""
    import json
    import socket

    sim_port, port = free_local_port(), free_local_port()
    control = start_simulator(procs, sim_port)
    start_tracker(procs, f"socket://127.0.0.1:{sim_port}", port)
    check = lambda: health(venv_bin, "tracker-server", port)  # noqa: E731
    wait_for(check, 0, "tracker-server healthy")
    with socket.create_connection(("127.0.0.1", control), timeout=5) as sock:
        sock.sendall(json.dumps({"cmd": "fault", "kind": "stall", "duration_s": 60}).encode() + b"\n")
        assert json.loads(sock.makefile().readline())["ok"] is True
    line = wait_for(check, 1, "tracker-server unhealthy while the device stalls")
    assert "device link" in line or "no tracker frame" in line, line


def test_tracker_without_a_device_is_unhealthy(procs: Processes, venv_bin: Path, tmp_path: Path) -> None:
    port = free_local_port()
    start_tracker(procs, f"serial://{tmp_path}/ttyUSB0?baud=115200", port)
    line = wait_for(lambda: health(venv_bin, "tracker-server", port), 1, "tracker-server answering")
    assert "device link" in line and "ttyUSB0" in line, line
    assert procs.procs["tracker-server"].poll() is None, "it keeps waiting for the device"


def test_tracker_on_a_serial_line_nobody_answers_is_unhealthy(procs: Processes, venv_bin: Path) -> None:
    """The adapter is there, the camera is not: the port opens, nothing answers."""
    master, slave = os.openpty()
    try:
        port = free_local_port()
        start_tracker(procs, f"serial://{os.ttyname(slave)}?baud=115200", port)
        line = wait_for(lambda: health(venv_bin, "tracker-server", port), 1, "tracker-server answering")
        assert "device link" in line, line
        # and it stays unhealthy while nothing answers
        time.sleep(3)
        assert health(venv_bin, "tracker-server", port)[0] == 1
    finally:
        os.close(master)
        os.close(slave)


def test_health_without_a_service(venv_bin: Path) -> None:
    for program in ("tracker-server", "registration-service"):
        code, line = health(venv_bin, program, free_local_port())
        assert code == 3 and "cannot connect" in line, (program, line)


def _service_config(tmp_path: Path, model: Path | None, planned: Path | None = None) -> Path:
    data = yaml.safe_load((ROOT / "configs" / "registration.yaml").read_text(encoding="utf-8"))
    if model is not None:
        data["model"] = str(model)
    if planned is not None:
        data["planned_landmarks"] = str(planned)
    # SetModel/SetPlannedLandmarks read only from allowed folders: the tests write their files in tmp_path.
    data["access"] = {"file_directories": [str(tmp_path)]}
    path = tmp_path / "registration.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def _start_service(
    procs: Processes, config: Path, tracker_port: int, sessions: Path, panel: str = "127.0.0.1:0"
) -> int:
    port = free_local_port()
    procs.start(
        "registration-service", "registration-service", "--config", str(config),
        "--tracker", f"127.0.0.1:{tracker_port}", "--port", str(port), "--session-dir", str(sessions),
        "--panel", panel,
    )  # fmt: skip
    return port


def test_registration_health_needs_the_tracker_and_its_inputs(
    procs: Processes, venv_bin: Path, tmp_path: Path
) -> None:
    tracker_port = free_local_port()
    port = _start_service(procs, _service_config(tmp_path, None), tracker_port, tmp_path / "sessions")
    assert "listening" in procs.first_line("registration-service")
    check = lambda: health(venv_bin, "registration-service", port)  # noqa: E731
    line = wait_for(check, 1, "registration-service answering without a tracker")
    assert "not subscribed to tracker-server" in line, line

    sim_port = free_local_port()
    start_simulator(procs, sim_port)
    start_tracker(procs, f"socket://127.0.0.1:{sim_port}", tracker_port)
    line = wait_for(check, 0, "registration-service healthy once subscribed")
    assert "ProximalFemur.ply" in line, line

    procs.kill("tracker-server")
    line = wait_for(check, 1, "registration-service unhealthy when the tracker goes away")
    assert "not subscribed" in line, line


def test_registration_service_without_its_panel_is_unhealthy_until_it_is_served(
    procs: Processes, venv_bin: Path, tmp_path: Path
) -> None:
    """The panel's port is taken: the service runs on (OpenIGTLink answers) but is unhealthy saying why, and
    healthy once the port is free and the panel served."""
    sim_port, tracker_port = free_local_port(), free_local_port()
    start_simulator(procs, sim_port)
    start_tracker(procs, f"socket://127.0.0.1:{sim_port}", tracker_port)
    busy = socket.socket()
    try:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        panel_port = busy.getsockname()[1]
        config = _service_config(tmp_path, None)
        port = _start_service(procs, config, tracker_port, tmp_path / "sessions", f"127.0.0.1:{panel_port}")
        assert "listening" in procs.first_line("registration-service")
        check = lambda: health(venv_bin, "registration-service", port)  # noqa: E731
        deadline = time.monotonic() + DEADLINE_S
        while True:  # until subscribed to the tracker: then the panel is the only thing missing
            code, line = check()
            assert code == 1 and f"workflow panel not served on 127.0.0.1:{panel_port}" in line, line
            if "not subscribed" not in line:
                break
            assert time.monotonic() < deadline, f"never subscribed: {line}"
            time.sleep(0.3)
    finally:
        busy.close()
    line = wait_for(check, 0, "registration-service healthy once its panel is served")
    with socket.create_connection(("127.0.0.1", panel_port), timeout=5) as http:
        http.sendall(b"GET /api/state HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        assert http.recv(64).startswith(b"HTTP/1."), "the panel does not answer"


FROZEN_UNHEALTHY_S = 10.0  # the requirement: a frozen tracker shows as unhealthy within 10 s


def test_registration_health_needs_a_live_tracker_stream(
    procs: Processes, venv_bin: Path, tmp_path: Path
) -> None:
    """A frozen tracker-server (SIGSTOP: its socket stays open, nothing is sent) makes registration-service
    unhealthy within 10 s; after SIGCONT it is healthy again on its own."""
    sim_port, tracker_port = free_local_port(), free_local_port()
    start_simulator(procs, sim_port)
    start_tracker(procs, f"socket://127.0.0.1:{sim_port}", tracker_port)
    port = _start_service(procs, _service_config(tmp_path, None), tracker_port, tmp_path / "sessions")
    assert "listening" in procs.first_line("registration-service")
    check = lambda: health(venv_bin, "registration-service", port)  # noqa: E731
    wait_for(check, 0, "registration-service healthy once subscribed")

    tracker = procs.procs["tracker-server"]
    os.killpg(tracker.pid, signal.SIGSTOP)
    try:
        frozen_at = time.monotonic()
        while True:
            code, line = check()
            if code == 1:
                break
            took = time.monotonic() - frozen_at
            assert took < FROZEN_UNHEALTHY_S, f"still healthy {took:.1f} s after the tracker froze: {line}"
            time.sleep(0.2)
        assert "tracker-server" in line and "silent" in line, line
        assert time.monotonic() - frozen_at < FROZEN_UNHEALTHY_S
        time.sleep(3.0)  # through a reconnect to the frozen process (the kernel still accepts)
        code, line = check()
        assert code == 1, line
    finally:
        os.killpg(tracker.pid, signal.SIGCONT)
    line = wait_for(check, 0, "registration-service healthy again once the tracker runs on")
    assert "subscribed to tracker-server" in line, line


def test_configured_model_that_cannot_be_loaded_stops_the_service_and_the_resume_gets_it(
    procs: Processes, venv_bin: Path, tmp_path: Path
) -> None:
    sessions = tmp_path / "sessions"
    broken = tmp_path / "bone.ply"
    broken.write_text("ply\nformat ascii 1.0\nelement vertex 3\n", encoding="utf-8")
    config = _service_config(tmp_path, broken)
    _start_service(procs, config, free_local_port(), sessions)
    proc = procs.procs["registration-service"]
    assert proc.wait(60) == 2, procs.log("registration-service")
    log = procs.log("registration-service")
    assert "configured model cannot be loaded" in log and str(broken) in log, log
    assert proc.stdout is not None and b"listening" not in proc.stdout.read()

    # The file is fixed (here: the bundled femur copied over it); the next start resumes the session that
    # the failed start opened, and it gets the configured model, not a session without one.
    broken.write_bytes(BUNDLED_FEMUR.read_bytes())
    procs.procs.pop("registration-service")
    port = _start_service(procs, config, free_local_port(), sessions)
    first = procs.first_line("registration-service")
    assert "(resumed)" in first, first
    code, line = health(venv_bin, "registration-service", port)
    assert code == 1 and "not subscribed" in line and "not loaded" not in line, line
    status = _regctl(venv_bin, port, "GetStatus")
    assert status["metadata"]["Model"] == str(broken.resolve()), status


def test_resumed_session_keeps_its_journaled_model_and_plan_after_a_crash(
    procs: Processes, venv_bin: Path, tmp_path: Path
) -> None:
    sessions = tmp_path / "sessions"
    port = _start_service(procs, _service_config(tmp_path, None), free_local_port(), sessions)
    assert "(new)" in procs.first_line("registration-service")
    other = _shifted_femur(tmp_path / "other-bone.ply")
    assert _regctl(venv_bin, port, "SetModel", f"File={other}")["ok"]
    plan = tmp_path / "plan.fcsv"
    plan.write_text(
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        + "".join(f"{i},{x},{y},{z},0,0,0,1,1,1,0,P-{i},,\n" for i, (x, y, z) in
                  enumerate([(-30, 12, -140), (-20, 40, -150), (-40, 30, -120), (-25, 20, -160)], 1)),
        encoding="utf-8",
    )  # fmt: skip
    assert _regctl(venv_bin, port, "SetPlannedLandmarks", f"File={plan}")["ok"]
    procs.kill("registration-service")  # a crash

    port = _start_service(procs, _service_config(tmp_path, None), free_local_port(), sessions)
    assert "(resumed)" in procs.first_line("registration-service")
    status = _regctl(venv_bin, port, "GetStatus")["metadata"]
    assert status["Model"] == str(other.resolve()), status
    assert status["PlannedLandmarks"] == "4", status


def _shifted_femur(path: Path) -> Path:
    """The bundled femur moved by 5 mm, as an ASCII PLY: another model than the configured one."""
    import numpy as np

    from registration_service.io.mesh import load_mesh

    mesh = load_mesh(BUNDLED_FEMUR)
    vertices = np.asarray(mesh.vertices) + 5.0
    triangles = np.asarray(mesh.triangles)
    header = (
        f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(triangles)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices)
    body += "".join(f"3 {a} {b} {c}\n" for a, b, c in triangles)
    path.write_text(header + body, encoding="utf-8")
    return path


def _regctl(bin_dir: Path, port: int, command: str, *attributes: str) -> dict[str, object]:
    import json

    done = subprocess.run(
        [str(bin_dir / "regctl"), "--port", str(port), "--json", "--timeout", "30", command, *attributes],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.stdout.strip(), done.stderr
    reply: dict[str, object] = json.loads(done.stdout)
    return reply
