"""Fixtures shared by every test area."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FEMUR = ROOT / "registration_service" / "data" / "ProximalFemur.ply"


@pytest.fixture(scope="session")
def igtl_peers() -> Path:
    """Folder holding the reference OpenIGTLink C++ peers (tools/build-igtl-peers.sh)."""
    env = os.environ.get("IGTL_PEERS")
    out = Path(env) if env else ROOT / ".peers"
    if not (out / "igtl_recv_count").exists():
        subprocess.run(["bash", str(ROOT / "tools" / "build-igtl-peers.sh"), str(out)], check=True)
    return out


@pytest.fixture(scope="session")
def venv_bin() -> Path:
    """Folder with the project's console scripts (tracker-server, vicra-sim, ...)."""
    exe = shutil.which("tracker-server")
    if exe:
        return Path(exe).parent
    return ROOT / ".venv" / "bin"
