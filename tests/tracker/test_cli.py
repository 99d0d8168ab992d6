"""The tracker-server command line: --help, --version, list-ports, bad usage, and the sim:// default."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from importlib.metadata import version
from pathlib import Path

import pytest

from navdemo.compose import free_local_port, wait_for_port

from .helpers import SIM_CONFIG, VENV_BIN, stop_process

pytestmark = pytest.mark.timeout(60)
EXE = str(VENV_BIN / "tracker-server")


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=30)


def test_help_and_version() -> None:
    result = _run("--help")
    assert result.returncode == 0
    assert "--device" in result.stdout and "list-ports" in result.stdout
    result = _run("--version")
    assert result.returncode == 0
    assert version("navreg") in result.stdout


def test_bad_usage_exits_2_naming_the_problem(tmp_path: Path) -> None:
    result = _run()
    assert result.returncode == 2 and "--config" in result.stderr
    result = _run("--config", str(tmp_path / "missing.yaml"))
    assert result.returncode == 2 and "missing.yaml" in result.stderr
    result = _run("--config", str(SIM_CONFIG), "--device", "usb://nothing")
    assert result.returncode == 2 and "--device" in result.stderr


def test_list_ports_runs() -> None:
    result = _run("list-ports")
    assert result.returncode == 0
    assert result.stdout.strip()  # either ports or the hint that there are none


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_sim_url_spawns_and_stops_the_simulator(igtl_peers: Path) -> None:
    """configs/sim.yaml as shipped (device sim://) works on its own and cleans up its simulator."""
    port = free_local_port()
    proc = subprocess.Popen(
        [EXE, "--config", str(SIM_CONFIG), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for_port(port, proc=proc)
        deadline = time.monotonic() + 15
        result = None
        while time.monotonic() < deadline:
            result = subprocess.run(
                [
                    str(igtl_peers / "igtl_recv_count"),
                    "127.0.0.1",
                    str(port),
                    "4",
                    "--expect-type",
                    "TRANSFORM",
                    "--timeout-ms",
                    "1000",
                ],
                capture_output=True,
                text=True,
                timeout=10,
            )
            if result.returncode == 0:
                break
        assert result is not None and result.returncode == 0, result.stdout
        children = _children(proc.pid)
        assert children, "vicra-sim child expected"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        for child in children:
            assert (
                not os.path.exists(f"/proc/{child}")
                or "Z" in Path(f"/proc/{child}/stat").read_text().split()[2]
            )
    finally:
        stop_process(proc)


def test_plus_xml_config_streams_its_transform_names(igtl_peers: Path) -> None:
    from .helpers import SimProcess, TrackerServerProcess

    sim = SimProcess(rate_hz=20)
    try:
        server = TrackerServerProcess(sim.url, config=SIM_CONFIG.parent / "plus-vicra.xml")
        try:
            deadline = time.monotonic() + 15
            names: set[str] = set()
            while time.monotonic() < deadline and len(names) < 4:
                result = subprocess.run(
                    [
                        str(igtl_peers / "igtl_recv_count"),
                        "127.0.0.1",
                        str(server.port),
                        "0",
                        "--duration-s",
                        "0.5",
                    ],
                    capture_output=True,
                    text=True,
                    timeout=10,
                )
                names |= {
                    line.split('device="')[1].split('"')[0]
                    for line in result.stdout.splitlines()
                    if "type=TRANSFORM" in line
                }
            assert names == {
                "StylusToTracker",
                "ReferenceToTracker",
                "StylusToReference",
                "StylusTipToReference",
            }
        finally:
            server.close()
    finally:
        sim.close()
