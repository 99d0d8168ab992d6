"""Fixtures for the tracker-server tests: tool definition files and a simulator on a pty."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from .helpers import REFERENCE_MARKERS, STYLUS_MARKERS, SimProcess, make_rom


@pytest.fixture
def rom_dir(tmp_path: Path) -> Path:
    roms = tmp_path / "roms"
    roms.mkdir()
    (roms / "stylus.rom").write_bytes(make_rom(2, STYLUS_MARKERS, "STYLUS"))
    (roms / "reference.rom").write_bytes(make_rom(1, REFERENCE_MARKERS, "REFERENCE"))
    return roms


@pytest.fixture
def sim_pty() -> Iterator[SimProcess]:
    sim = SimProcess(rate_hz=50)
    yield sim
    sim.close()
