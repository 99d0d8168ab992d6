"""ndicapi (module ``ndicapy``) as a real, independent client of vicra-sim (ndi-capi.md §12a)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import serial

from protocols.ndi import HandleStatus, ToolTransform, pose_matrix

from .conftest import REFERENCE_ROM, STYLUS_ROM, TOOL_ROM, SimProcess, run_client


def _setup(path: str, roms: list[str]) -> tuple[Any, list[int]]:
    import ndicapy

    assert ndicapy.ndiProbe(path) == ndicapy.NDI_OKAY
    d = ndicapy.ndiOpen(path)
    assert d is not None
    assert ndicapy.ndiCommand(d, "INIT:") == "OKAY"
    assert ndicapy.ndiCommand(d, "COMM:50000") == "OKAY"
    handles = []
    for rom in roms:
        ndicapy.ndiCommand(d, "PHRQ:*********1****")
        ph = ndicapy.ndiGetPHRQHandle(d)
        assert ndicapy.ndiPVWRFromFile(d, ph, rom) == 0
        assert ndicapy.ndiCommand(d, f"PINIT:{ph:02X}") == "OKAY"
        assert ndicapy.ndiCommand(d, f"PENA:{ph:02X}D") == "OKAY"
        handles.append(ph)
    return d, handles


def _bx_tools(d: Any, handles: list[int]) -> dict[int, Any]:
    import ndicapy

    ndicapy.ndiCommand(d, "BX:0801")
    return {
        ph: (
            ndicapy.ndiGetBXTransform(d, bytes([ph])),
            ndicapy.ndiGetBXPortStatus(d, bytes([ph])),
            ndicapy.ndiGetBXFrame(d, bytes([ph])),
        )
        for ph in handles
    }


def _tx_tools(d: Any, handles: list[int]) -> dict[int, Any]:
    import ndicapy

    ndicapy.ndiCommand(d, "TX:0801")
    return {
        ph: (
            ndicapy.ndiGetTXTransform(d, bytes([ph])),
            ndicapy.ndiGetTXPortStatus(d, bytes([ph])),
            ndicapy.ndiGetTXFrame(d, bytes([ph])),
        )
        for ph in handles
    }


def _pose(values: tuple[float, ...]) -> np.ndarray:
    return pose_matrix(ToolTransform(1, HandleStatus.VALID, values[0:4], values[4:7], values[7], 0x31, 0))  # type: ignore[arg-type]


def _assert_close_pose(
    measured: np.ndarray, truth: list[list[float]], mm: float = 1.0, deg: float = 0.5
) -> None:
    t = np.array(truth)
    assert np.linalg.norm(measured[:3, 3] - t[:3, 3]) < mm
    cos = (np.trace(measured[:3, :3].T @ t[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < deg


def client_session(path: str) -> dict[str, Any]:
    """Three tools, the third hidden by the test: BX and TX, frames, TSTOP, break reset."""
    import ndicapy

    d, handles = _setup(path, [STYLUS_ROM, REFERENCE_ROM, TOOL_ROM])
    out: dict[str, Any] = {"handles": handles}
    out["ver"] = ndicapy.ndiCommand(d, "VER:0")
    out["phinf"] = ndicapy.ndiCommand(d, f"PHINF:{handles[0]:02X}0005")
    try:
        ndicapy.ndiCommand(d, "TX:0801")
        out["tx_before_tstart"] = None
    except OSError as exc:
        out["tx_before_tstart"] = str(exc)
    assert ndicapy.ndiCommand(d, "TSTART:") == "OKAY"
    out["bx1"] = _bx_tools(d, handles)
    time.sleep(0.25)
    out["bx2"] = _bx_tools(d, handles)
    # BX then TX in the same frame: both encodings must carry the same data.
    for _ in range(10):
        bx = _bx_tools(d, handles)
        tx = _tx_tools(d, handles)
        if bx[handles[0]][2] == tx[handles[0]][2]:
            out["same_frame"] = (bx, tx)
            break
    try:
        ndicapy.ndiCommand(d, "NOSUCH:")
        out["unknown"] = None
    except OSError as exc:
        out["unknown"] = str(exc)
    assert ndicapy.ndiCommand(d, "TSTOP:") == "OKAY"
    start = time.monotonic()
    out["reset"] = ndicapy.ndiRESET(d)
    out["reset_s"] = time.monotonic() - start
    assert ndicapy.ndiCommand(d, "INIT:") == "OKAY"
    try:
        ndicapy.ndiCommand(d, "TSTART:")
        ndicapy.ndiCommand(d, "BX:0801")
        out["after_reset_bx_count"] = ndicapy.ndiGetBXPortStatus(d, bytes([handles[0]]))
    except OSError as exc:
        out["after_reset_bx_count"] = str(exc)
    ndicapy.ndiClose(d)
    return out


def test_ndicapy_session_matches_ground_truth(sim: SimProcess) -> None:
    sim.ok({"cmd": "hide", "tool": "Tool"})
    truth = sim.ok({"cmd": "ground_truth"})
    out = run_client(client_session, sim.endpoint)
    stylus, reference, tool = out["handles"]
    assert len({stylus, reference, tool}) == 3
    assert "Freeze Tag:" in out["ver"]
    assert out["phinf"].startswith("02")  # main type pointer
    assert out["phinf"][33:].rstrip() == "NAVREG-STYLUS-1"
    assert out["tx_before_tstart"] is not None and "0x0c" in out["tx_before_tstart"].lower()
    assert out["unknown"] is not None and "0x01" in out["unknown"].lower()

    for key in ("bx1", "bx2"):
        bx = out[key]
        for handle, name in ((stylus, "Stylus"), (reference, "Reference")):
            transform, port_status, _ = bx[handle]
            assert isinstance(transform, tuple), transform
            assert port_status == 0x31
            _assert_close_pose(_pose(transform), truth["tools"][name]["ToTracker"])
            assert 0 < transform[7] < 0.75  # RMS fit error, mm
        assert bx[tool][0] == "MISSING" and bx[tool][1] == 0x31
    assert out["bx2"][stylus][2] > out["bx1"][stylus][2]  # 20 Hz frame counter advances

    bx, tx = out["same_frame"]
    for handle in (stylus, reference):
        b, t = np.array(bx[handle][0]), np.array(tx[handle][0])
        assert np.abs(b[:4] - t[:4]).max() <= 1e-4 + 1e-7
        assert np.abs(b[4:7] - t[4:7]).max() <= 0.01 + 1e-4
        assert abs(b[7] - t[7]) <= 1e-4 + 1e-7
    assert tx[tool][0] == "MISSING"

    assert out["reset"] == "RESET"
    assert out["reset_s"] < 1.0
    # The reset freed every handle: the old handle is unknown to the fresh device.
    assert not isinstance(out["after_reset_bx_count"], str)
    assert out["after_reset_bx_count"] == 0


def client_three_visible_bx(path: str) -> str:
    import ndicapy

    d, _ = _setup(path, [STYLUS_ROM, REFERENCE_ROM, TOOL_ROM])
    ndicapy.ndiCommand(d, "TSTART:")
    try:
        ndicapy.ndiCommand(d, "BX:0801")
        result = "no error"
    except UnicodeDecodeError as exc:
        result = f"UnicodeDecodeError at byte {exc.object[exc.start]:#x}"
    tx = ndicapy.ndiCommand(d, "TX:0801")
    ndicapy.ndiClose(d)
    return result + " | " + tx[:2]


def test_three_visible_tools_over_bx_hit_the_binding_bug(sim: SimProcess) -> None:
    """ISS46 fidelity: 3 valid tools make a 129-byte BX body whose length byte 0x81 is not UTF-8."""
    result = run_client(client_three_visible_bx, sim.endpoint)
    assert result == "UnicodeDecodeError at byte 0x81 | 03"


def client_left_at_115200(path: str) -> dict[str, Any]:
    import ndicapy

    d = ndicapy.ndiOpen(path)
    assert ndicapy.ndiCommand(d, "INIT:") == "OKAY"
    assert ndicapy.ndiCommand(d, "COMM:50000") == "OKAY"
    ndicapy.ndiClose(d)  # like scikit-surgery: the device stays at 115200
    # A host at 9600 gets no answer (strict baud emulation).
    with serial.Serial(path, 9600, timeout=0.5) as port:
        port.write(b"INIT:E3A5\r")
        silent = port.read(64)
    start = time.monotonic()
    probe = ndicapy.ndiProbe(path)
    probe_s = time.monotonic() - start
    d = ndicapy.ndiOpen(path)
    init = ndicapy.ndiCommand(d, "INIT:")
    ndicapy.ndiClose(d)
    return {"silent": silent, "probe": probe, "probe_s": probe_s, "init": init}


def test_probe_recovers_device_left_at_115200(sim: SimProcess) -> None:
    out = run_client(client_left_at_115200, sim.endpoint)
    assert out["silent"] == b""
    assert out["probe"] == 0
    assert out["probe_s"] < 3.0
    assert out["init"] == "OKAY"
    assert sim.ok({"cmd": "status"})["baud"] == 9600


def test_bad_command_crc_gives_error04(sim: SimProcess) -> None:
    with serial.Serial(sim.endpoint, 9600, timeout=1.0) as port:
        port.write(b"INIT:E3A6\r")
        assert port.read_until(b"\r") == b"ERROR046802\r"
        port.write(b"INIT:E3A5\r")
        assert port.read_until(b"\r") == b"OKAYA896\r"
        port.write(b"PHSR 00\r")  # space form, no CRC
        assert port.read_until(b"\r") == b"00" + b"%04X\r" % __import__("protocols.ndi").ndi.crc16(b"00")


def client_tcp(host: str, port: int) -> dict[str, Any]:
    import ndicapy

    d = ndicapy.ndiOpenNetwork(host, port)
    assert d is not None
    assert ndicapy.ndiCommand(d, "INIT:") == "OKAY"
    ndicapy.ndiCommand(d, "PHRQ:*********1****")
    ph = ndicapy.ndiGetPHRQHandle(d)
    assert ndicapy.ndiPVWRFromFile(d, ph, STYLUS_ROM) == 0
    assert ndicapy.ndiCommand(d, f"PINIT:{ph:02X}") == "OKAY"
    assert ndicapy.ndiCommand(d, f"PENA:{ph:02X}D") == "OKAY"
    assert ndicapy.ndiCommand(d, "TSTART:") == "OKAY"
    out = _bx_tools(d, [ph])
    ndicapy.ndiCommand(d, "TSTOP:")
    ndicapy.ndiCloseNetwork(d)
    return {"ph": ph, "bx": out}


def test_ndicapy_over_tcp(sim_factory: Any) -> None:
    sim = sim_factory("--tcp", "127.0.0.1:0")
    host, port = sim.endpoint.rsplit(":", 1)
    truth = sim.ok({"cmd": "ground_truth"})
    out = run_client(client_tcp, host, int(port))
    transform, port_status, _ = out["bx"][out["ph"]]
    assert port_status == 0x31
    _assert_close_pose(_pose(transform), truth["tools"]["Stylus"]["ToTracker"])


def client_disabled(path: str) -> dict[str, Any]:
    import ndicapy

    assert ndicapy.ndiProbe(path) == ndicapy.NDI_OKAY
    d = ndicapy.ndiOpen(path)
    ndicapy.ndiCommand(d, "INIT:")
    handles = []
    for rom in (STYLUS_ROM, REFERENCE_ROM):
        ndicapy.ndiCommand(d, "PHRQ:*********1****")
        ph = ndicapy.ndiGetPHRQHandle(d)
        ndicapy.ndiPVWRFromFile(d, ph, rom)
        ndicapy.ndiCommand(d, f"PINIT:{ph:02X}")
        handles.append(ph)
    ndicapy.ndiCommand(d, f"PENA:{handles[1]:02X}S")  # the stylus stays initialised but disabled
    ndicapy.ndiCommand(d, "TSTART:")
    out = {"tx": _tx_tools(d, handles), "bx": _bx_tools(d, handles)}
    ndicapy.ndiClose(d)
    return out


def test_initialised_but_disabled_handle(sim: SimProcess) -> None:
    out = run_client(client_disabled, sim.endpoint)
    for key in ("tx", "bx"):
        (stylus, reference) = out[key].values()
        assert stylus[0] == "DISABLED", key
        assert isinstance(reference[0], tuple) and reference[1] == 0x31, key
    assert out["tx"][min(out["tx"])][1] == 0x11  # TX still carries the port status: occupied + initialised
