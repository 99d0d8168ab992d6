"""scikit-surgerynditracker as a real client of vicra-sim (ndi-capi.md §5.2)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .conftest import REFERENCE_ROM, STYLUS_ROM, TOOL_ROM, SimProcess, run_client


def client_sks(path: str, roms: list[str], frames: int) -> dict[str, Any]:
    from sksurgerynditracker.nditracker import NDITracker

    tracker = NDITracker({"tracker type": "polaris", "serial port": path, "romfiles": roms})
    tracker.start_tracking()
    results = [tracker.get_frame() for _ in range(frames)]
    capture = tracker._capture_string
    tracker.stop_tracking()
    tracker.close()
    port_handles, _, frame_numbers, tracking, quality = results[-1]
    return {
        "capture": capture,
        "port_handles": list(port_handles),
        "frames": [list(r[2]) for r in results],
        "tracking": [np.asarray(t).tolist() for t in tracking],
        "quality": list(quality),
        "last_frames": list(frame_numbers),
    }


def _check_poses(out: dict[str, Any], truth: dict[str, Any], names: list[str]) -> None:
    assert len(out["tracking"]) == len(names)
    for matrix, quality, name in zip(out["tracking"], out["quality"], names, strict=True):
        m = np.array(matrix)
        t = np.array(truth["tools"][name]["ToTracker"])
        assert np.isfinite(m).all(), name
        assert np.linalg.norm(m[:3, 3] - t[:3, 3]) < 1.0, name
        assert np.abs(m[:3, :3] - t[:3, :3]).max() < 0.01, name
        assert 0 < quality < 0.75


def test_sksurgery_polaris_bx_two_roms(sim: SimProcess) -> None:
    truth = sim.ok({"cmd": "ground_truth"})
    out = run_client(client_sks, sim.endpoint, [STYLUS_ROM, REFERENCE_ROM], 3)
    assert out["capture"] == "BX:0801"
    _check_poses(out, truth, ["Stylus", "Reference"])
    status = sim.ok({"cmd": "status"})
    assert {h["tool"] for h in status["handles"].values()} == {"Stylus", "Reference"}
    assert status["baud"] == 115200  # close() leaves the device at 115200, as on hardware


def test_sksurgery_spectra_freeze_tag_tx_three_roms(sim_factory: Any) -> None:
    sim = sim_factory("--freeze-tag", "Polaris Spectra Rev 007", "--seed", "5")
    truth = sim.ok({"cmd": "ground_truth"})
    out = run_client(client_sks, sim.endpoint, [STYLUS_ROM, REFERENCE_ROM, TOOL_ROM], 3)
    assert out["capture"] == "TX:0801"
    _check_poses(out, truth, ["Stylus", "Reference", "Tool"])


def client_sks_vega(host: str, port: int, roms: list[str], stub_dir: str) -> dict[str, Any]:
    import os

    # scikit-surgery runs `ping -c 1 HOST` before connecting; this machine has no ping binary, so a stub
    # that reports the host reachable stands in for it (the connection itself is real TCP).
    os.environ["PATH"] = stub_dir + os.pathsep + os.environ.get("PATH", "")
    from sksurgerynditracker.nditracker import NDITracker

    tracker = NDITracker({"tracker type": "vega", "ip address": host, "port": port, "romfiles": roms})
    tracker.start_tracking()
    port_handles, _, _, tracking, quality = tracker.get_frame()
    tracker.stop_tracking()
    tracker.close()
    return {"tracking": [np.asarray(t).tolist() for t in tracking], "quality": list(quality)}


def test_sksurgery_vega_over_tcp(sim_factory: Any, tmp_path: Any) -> None:
    sim = sim_factory("--tcp", "127.0.0.1:0")
    host, port = sim.endpoint.rsplit(":", 1)
    stub = tmp_path / "ping"
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    truth = sim.ok({"cmd": "ground_truth"})
    out = run_client(client_sks_vega, host, int(port), [STYLUS_ROM, REFERENCE_ROM], str(tmp_path))
    _check_poses(out, truth, ["Stylus", "Reference"])
