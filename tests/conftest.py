"""Fixtures shared by every test area."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FEMUR = ROOT / "registration_service" / "data" / "ProximalFemur.ply"


def free_port() -> int:
    """An ephemeral TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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
